"""so3jax's train step against the paper's public PyTorch code, side by side: images/s and their ratio.

    python -m experiments.benchmark_reference --reference=PATH/TO/LearningSO3fromImages \
        --torch_python=PATH/TO/TORCH_ENV/bin/python [--shapes=256x10,32x5] [--rounds=5] [--steps=2] [--pose_first]

A benchmark, not a test, and nothing in the suite needs its inputs. ``--reference`` is a
checkout of the paper's public code (github.com/jjmason687/LearningSO3fromImages) that
you fetched; it is used as it is, never edited or installed. ``--torch_python`` is the
interpreter of an environment of your own with a CPU build of torch and the packages the
paper's modules import (numpy, scipy, matplotlib, pandas, plotly, tensorboard): torch
never goes into so3jax's environment. That side runs in `experiments.reference_torch_worker`,
whose docstring lists the import shim it needs and how it builds the paper's step
(``scripts/train_devs_v2.py``: its model, ``devs_loss_plus_energy``, Adam and scheduler).

This process is the JAX side: the train step that `experiments.run` builds on the
default config (`experiments.train_step_timing.training_spec`: the fast CPU layers,
chunking, and the XLA flags of `experiments.xla_cpu`). Both sides get the same uniform
random windows of each shape ``BxT`` (batch x frames), written once to a temporary
``.npy``, and are pinned to the same ``--threads`` cores (``sched_setaffinity`` before
either starts, and ``torch.set_num_threads``). Both run with glibc's malloc on huge pages:
this process restarts itself with the tunable (`experiments.xla_cpu`) and the torch
worker inherits it, so each side is at its best; ``env -u GLIBC_TUNABLES
SO3JAX_NO_HUGE_PAGES=1`` runs both without. After compiling and two warm-up steps on
each side, every round times ``--steps`` steps of each shape on one side then the other
(the order alternates between rounds), so a change of machine load hits both. It prints
per shape the median step and images/s (``B * T`` frames a step) of each side, the ratio
of medians, and the median of the per-round ratios (the figure that load shifts least).

``--pose_first`` also times the two steps the pose-first method (`so3jax.pose_init`,
`experiments/configs/pose.py`) spends its training time in, built as training builds
them (`experiments.train_step_timing`):

- **fine-tune**: the paper's train step with the pose config's spec and recipe
  (`so3jax.train.model_spec_from_config`, `so3jax.train.recipe_from_config`: time in
  frames, 4 RK4 substeps a frame, the encoder and ``J`` held by ``optax.set_to_zero``) at
  the config's batch ``B x T`` = 32 x 10, on the same windows as the paper's step at that
  shape; an image is one of the ``B * T`` window frames, as above.
- **amortise**: `so3jax.pose_init.make_amortise_step` (the step of
  `so3jax.pose_init.amortise`) with the config's ``amortise_batch`` = 64 frames a step,
  drawn from 4096 uniform random frames with random rotations; an image is one encoded
  frame (each is also decoded once, from its rotation: 64 encoded and 64 decoded images a
  step, against the window step's ``B T`` encoded and ``B (2 T - 1)`` decoded).
- **amortise, encoder alone**: the step of the stage's second phase
  (``config.pose_init.amortise_encoder_steps``: the encoder's regression and its update,
  nothing decoded), on the same frames; an image is one encoded frame.

Both are compared with the paper's step at the pose config's shape (``32x10``, added to
``--shapes`` when missing): their images/s over the paper's images/s at 32 x 10, as a
ratio of medians and as the median of per-round ratios. In every round they are timed
right beside the paper-architecture step and the paper's step of that shape (order
``so3jax, fine-tune, amortise, amortise-encoder, paper``, reversed every other round),
after compiling and two warm-up steps each. Without the flag none of this runs and the output is as before.

``--layers`` also times each of the architecture's eight convolutions alone
(`experiments.train_step_timing.CONV_LAYERS`) at each ``--layer_images`` count (80: one
of training's chunks; 320: the paper's one call for the encoder at 32 x 10), forward and
backward (the kernel, bias and input gradients; no input gradient for the first encoder
layer, whose input is the images): so3jax's layer as training computes it
(`so3jax.layers.conv2d` or `upsample_conv2d` with the spec's ``conv_impl``, each part
jitted alone) against the paper's ``Conv2d`` / stride-1 ``ConvTranspose2d`` through
torch's own ops (``conv2d``, ``conv_transpose2d``, ``aten.convolution_backward``) in the
worker, on random tensors of the same shapes. Rounds interleave the two sides layer by
layer, ``--steps`` calls each, after ``--layer_settle`` seconds of waiting (so the other
side's worker threads have stopped spinning). It prints the median milliseconds of each
part, their ratio, and each network's sums: which layers the paper's oneDNN kernels run
faster. ``--shapes=`` (empty) times the layers alone.
"""

import os
import sys

from experiments import xla_cpu


def _pin_threads() -> int:
    # Before jax starts its thread pools: they are sized from the cores this process may use.
    threads = next((int(arg.split("=", 1)[1]) for arg in sys.argv if arg.startswith("--threads=")), 0)
    cores = sorted(os.sched_getaffinity(0))
    if threads > 0:
        os.sched_setaffinity(0, cores[:threads])
    return len(os.sched_getaffinity(0))


_CORES = _pin_threads()
# Before jax is imported: malloc on huge pages and XLA's training flags (experiments/xla_cpu.py).
xla_cpu.prepare_process(__name__)

import json  # noqa: E402
import pathlib  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from experiments.configs import pose  # noqa: E402
from experiments.train_step_timing import (  # noqa: E402
    CONV_LAYERS,
    CompiledAmortiseStep,
    CompiledTrainStep,
    JaxConvLayer,
    training_spec,
)
from so3jax import so3  # noqa: E402

_REFERENCE = flags.DEFINE_string("reference", None, "checkout of the paper's public code", required=True)
_TORCH_PYTHON = flags.DEFINE_string("torch_python", None, "python of an environment with CPU torch", required=True)
_SHAPES = flags.DEFINE_list("shapes", ["256x10", "32x5"], "BATCHxFRAMES window batches to time")
_ROUNDS = flags.DEFINE_integer("rounds", 5, "interleaved rounds")
_STEPS = flags.DEFINE_integer("steps", 2, "timed steps a side, a shape and a round")
_THREADS = flags.DEFINE_integer("threads", 0, "cores for both sides (0: every core this process may use)")
_SEED = flags.DEFINE_integer("seed", 0, "seed of the random windows")
_POSE_FIRST = flags.DEFINE_boolean(
    "pose_first", False, "also time the pose-first fine-tuning and amortise steps (experiments/configs/pose.py)"
)
_LAYERS = flags.DEFINE_boolean(
    "layers", False, "also time every convolution layer alone, forward and backward, on both sides"
)
_SETTLE = flags.DEFINE_float(
    "layer_settle", 0.1, "seconds to wait before each side's layer calls with --layers (idle worker threads)"
)
_LAYER_IMAGES = flags.DEFINE_list(
    "layer_images", ["80", "320"], "images a layer call with --layers (80: one of training's chunks)"
)

# Frames the amortise step draws its batches from: only a gather of its batch reads them.
AMORTISE_POOL = 4096
AMORTISE_SIDES = ("amortise", "amortise-encoder")  # the stage's joint phase, then the encoder's alone

WORKER = pathlib.Path(__file__).with_name("reference_torch_worker.py")


def parse_shape(text: str) -> tuple[int, int]:
    """``"256x10"`` -> ``(256, 10)``; raises `app.UsageError` naming ``--shapes`` otherwise."""
    try:
        batch, frames = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise app.UsageError(f"--shapes: {text!r} is not BATCHxFRAMES, e.g. 256x10") from None
    if batch < 1 or frames < 3:
        raise app.UsageError(f"--shapes: {text!r} needs a batch >= 1 and >= 3 frames")
    return batch, frames


def parse_count(text: str) -> int:
    """``"80"`` -> 80; raises `app.UsageError` naming ``--layer_images`` otherwise."""
    try:
        count = int(text)
    except ValueError:
        count = 0
    if count < 1:
        raise app.UsageError(f"--layer_images: {text!r} is not a positive number of images")
    return count


def check_inputs() -> None:
    """Names the flag and what to do when the checkout or the interpreter is not usable."""
    script = pathlib.Path(_REFERENCE.value) / "scripts" / "train_devs_v2.py"
    if not script.is_file():
        raise app.UsageError(
            f"--reference: {script} not found; pass the root of a checkout of jjmason687/LearningSO3fromImages"
        )
    python = pathlib.Path(_TORCH_PYTHON.value)
    if not (python.is_file() and os.access(python, os.X_OK)):
        raise app.UsageError(
            f"--torch_python: {python} is not an executable; pass the python of a CPU-torch environment"
        )


class TorchWorker:
    """The paper's side in a child process (`experiments.reference_torch_worker`)."""

    def __init__(self, python: str, reference: str, threads: int):
        self.process = subprocess.Popen(
            [python, str(WORKER), f"--reference={reference}", f"--threads={threads}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        self.info = self._reply()

    def _reply(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise SystemExit(
                f"the torch worker exited (code {self.process.wait()}); its error is above. Check that "
                f"--torch_python has torch, numpy, scipy, matplotlib, pandas, plotly and tensorboard"
            )
        return json.loads(line)

    def request(self, **request) -> dict:
        """Sends one request and waits for its reply."""
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        return self._reply()

    def close(self) -> None:
        """Asks the worker to exit and waits for it."""
        if self.process.poll() is None:
            self.process.stdin.write(json.dumps({"op": "exit"}) + "\n")
            self.process.stdin.close()
            self.process.wait()


def report(shapes: list[tuple[int, int]], seconds: dict) -> None:
    """Prints the medians, rates and ratios of the timed rounds."""
    print(
        f"{'shape':>8s} {'so3jax s':>9s} {'paper s':>9s} {'so3jax img/s':>13s} {'paper img/s':>12s}"
        f" {'ratio':>6s} {'per-round ratio (median, min-max)':>34s}"
    )
    for batch, frames in shapes:
        name = f"{batch}x{frames}"
        jax_rounds, torch_rounds = seconds["so3jax"][name], seconds["paper"][name]
        jax_s = statistics.median(t for r in jax_rounds for t in r)
        torch_s = statistics.median(t for r in torch_rounds for t in r)
        ratios = [statistics.median(t) / statistics.median(j) for j, t in zip(jax_rounds, torch_rounds, strict=True)]
        images = batch * frames
        print(
            f"{name:>8s} {jax_s:9.3f} {torch_s:9.3f} {images / jax_s:13.1f} {images / torch_s:12.1f}"
            f" {torch_s / jax_s:6.2f} {statistics.median(ratios):14.2f} ({min(ratios):.2f}-{max(ratios):.2f})"
        )
    print("ratio: so3jax images/s over the paper's (> 1: so3jax is faster).")


def pose_report(shape: tuple[int, int], steps: dict, seconds: dict) -> None:
    """Prints the pose-first steps' medians and rates, and their ratio to the paper's step at ``shape``.

    Args:
      shape: the paper's step they are compared with (the pose config's batch x frames).
      steps: ``{"fine-tune": CompiledTrainStep, "amortise": CompiledAmortiseStep,
        "amortise-encoder": CompiledAmortiseStep}``.
      seconds: the timed rounds: ``seconds[side][shape name]`` a list of rounds, each a list of
        step times; the pose-first sides are the keys of ``steps``, filed under ``shape``.
    """
    batch, frames = shape
    name = f"{batch}x{frames}"
    paper_rounds = seconds["paper"][name]
    paper_rate = batch * frames / statistics.median(t for r in paper_rounds for t in r)
    images = {"fine-tune": batch * frames, **{side: steps[side].batch_size for side in AMORTISE_SIDES}}
    print(
        f"pose-first steps (experiments/configs/pose.py) against the paper's step at {name} "
        f"({paper_rate:.1f} images/s):"
    )
    print(
        f"{'step':>22s} {'images':>6s} {'s a step':>9s} {'img/s':>8s} {'ratio':>6s}"
        f" {'per-round ratio (median, min-max)':>34s}"
    )
    labels = {
        "fine-tune": f"fine-tune {name}",
        "amortise": f"amortise {images['amortise']} frames",
        "amortise-encoder": f"encoder alone {images['amortise-encoder']}",
    }
    for side, label in labels.items():
        rounds = seconds[side][name]
        step_s = statistics.median(t for r in rounds for t in r)
        ratios = [
            images[side] / statistics.median(own) / (batch * frames / statistics.median(paper))
            for own, paper in zip(rounds, paper_rounds, strict=True)
        ]
        print(
            f"{label:>22s} {images[side]:6d} {step_s:9.3f} {images[side] / step_s:8.1f} "
            f"{images[side] / step_s / paper_rate:6.2f} {statistics.median(ratios):14.2f} "
            f"({min(ratios):.2f}-{max(ratios):.2f})"
        )
    print(
        "images: fine-tune, the B*T window frames a step (as above); amortise, the frames a step encodes (each also "
        "decoded once, from its rotation; the encoder's phase alone decodes none). ratio: the step's images/s over "
        "the paper's step's (> 1: faster)."
    )


def time_layers(worker: TorchWorker, impl: str, counts: list[int], rounds: int, repeats: int, seed: int) -> dict:
    """Every `CONV_LAYERS` layer at each image count, both sides, in interleaved rounds.

    Returns:
      ``seconds[(count, layer name)][side][part]``: every timed call's wall seconds, side
      ``"so3jax"`` or ``"paper"``, part ``"forward"`` or ``"backward"``.
    """
    own = {}
    for count in counts:
        for index, layer in enumerate(CONV_LAYERS):
            own[count, layer.name] = JaxConvLayer(layer, count, impl, seed + index)
            worker.request(
                op="layer", name=f"{count}:{layer.name}", images=count, seed=seed + index, repeats=1,
                **layer.worker_request(),
            )  # fmt: skip
    seconds = {key: {side: {"forward": [], "backward": []} for side in ("so3jax", "paper")} for key in own}
    for index in range(rounds):
        for (count, name), timer in own.items():
            for side in ("so3jax", "paper") if index % 2 == 0 else ("paper", "so3jax"):
                time.sleep(_SETTLE.value)  # the other side's worker threads stop spinning
                if side == "so3jax":
                    timed = timer.time(repeats)
                else:
                    timed = worker.request(op="layer", name=f"{count}:{name}", repeats=repeats)
                for part in ("forward", "backward"):
                    seconds[count, name][side][part].extend(timed[part])
    return seconds


def _print_layer_row(label: str, row: list[float]) -> None:
    # row: so3jax forward, paper forward, so3jax backward, paper backward (ms).
    cells = " ".join(f"{value:10.2f}" for value in row)
    print(f"{label:28s} {cells} {(row[1] + row[3]) / (row[0] + row[2]):6.2f}")


def layer_report(counts: list[int], seconds: dict) -> None:
    """Prints each layer's median forward and backward on both sides, and per network."""
    median_ms = lambda values: 1e3 * statistics.median(values)  # noqa: E731
    for count in counts:
        print(f"convolution layers alone, {count} images a call (ms; backward: the kernel, bias and input gradients):")
        print(
            f"{'layer':28s} {'so3jax fwd':>10s} {'paper fwd':>10s} {'so3jax bwd':>10s} {'paper bwd':>10s} {'ratio':>6s}"
        )
        totals = {}
        for layer in CONV_LAYERS:
            parts = seconds[count, layer.name]
            row = [median_ms(parts[side][part]) for part in ("forward", "backward") for side in ("so3jax", "paper")]
            network = layer.name.split("/")[0]
            totals[network] = [a + b for a, b in zip(totals.get(network, [0.0] * 4), row, strict=True)]
            _print_layer_row(layer.name + ("" if layer.input_grad else " *"), row)
        for network, row in totals.items():
            _print_layer_row(f"{network}, sum", row)
    print(
        "ratio: the paper's forward + backward over so3jax's (> 1: so3jax is faster). *: no input gradient "
        "(the images are not differentiated). so3jax's upsampling layers take the low-resolution input "
        "(polyphase, `so3jax.layers.upsample_conv2d`); the paper's ConvTranspose2d the max-unpooled one."
    )


def _pose_steps(config, windows: np.ndarray, seed: int) -> dict:
    """The pose-first fine-tuning step on ``windows`` and the amortise step on random frames, compiled.

    The fine-tuning windows get the encoder's leading context frames (random ones) in
    front of ``windows``: the step reads them and predicts the same ``B x T`` frames.
    """
    rng = np.random.default_rng(seed)
    context = int(config.model.encoder_context) - 1
    lead = rng.uniform(size=(windows.shape[0], context, *windows.shape[2:])).astype(windows.dtype)
    windows = np.concatenate([lead, windows], axis=1)
    pool = rng.integers(0, 256, size=(AMORTISE_POOL, 28, 28, 3), dtype=np.uint8)
    targets = np.asarray(so3.quaternion_to_rotation(jnp.asarray(rng.normal(size=(AMORTISE_POOL, 4)), jnp.float32)))
    return {
        "fine-tune": CompiledTrainStep.from_config(config, jnp.asarray(windows)),
        "amortise": CompiledAmortiseStep(config, pool, targets),
        "amortise-encoder": CompiledAmortiseStep(config, pool, targets, encoder_only=True),
    }


def main(argv):
    del argv
    check_inputs()
    shapes = [parse_shape(text) for text in _SHAPES.value]
    pose_config = pose.get_config() if _POSE_FIRST.value else None
    pose_shape = None
    if pose_config is not None:
        pose_shape = (int(pose_config.training.batch_size), int(pose_config.training.seq_len))
        if pose_shape not in shapes:
            shapes.append(pose_shape)  # the paper's step the pose-first steps are compared with
    spec = training_spec()
    counts = [parse_count(text) for text in _LAYER_IMAGES.value] if _LAYERS.value else []
    if not shapes and not counts:
        raise app.UsageError("--shapes is empty and neither --pose_first nor --layers is set: nothing to time")
    load_before = os.getloadavg()
    worker = TorchWorker(_TORCH_PYTHON.value, _REFERENCE.value, _CORES)
    try:
        print(
            f"so3jax: jax {jax.__version__}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, conv {spec.conv_impl}, "
            f"pool {spec.pool_impl}, chunk {spec.conv_chunk_size}, decoder {spec.decoder_kind}; "
            f"paper: torch {worker.info['torch']}, {worker.info['threads']} threads; {_CORES} cores each"
        )
        for shim in worker.info["shims"]:
            print(f"import shim: {shim}")
        steps, pose_steps = {}, {}
        with tempfile.TemporaryDirectory() as tmp:
            rng = np.random.default_rng(_SEED.value)
            for batch, frames in shapes:
                name = f"{batch}x{frames}"
                windows = rng.uniform(size=(batch, frames, 28, 28, 3)).astype(np.float32)
                np.save(f"{tmp}/{name}.npy", windows)
                steps[name] = CompiledTrainStep(spec, jnp.asarray(windows))
                jax_losses = [float(steps[name].step()["total"]) for _ in range(2)]
                torch_losses = worker.request(op="setup", name=name, windows=f"{tmp}/{name}.npy", warmup=2)["losses"]
                print(
                    f"{name}: so3jax compiled in {steps[name].compile_seconds:.1f} s; warm-up losses "
                    f"so3jax {np.round(jax_losses, 4).tolist()}, paper {np.format_float_scientific(torch_losses[-1], 3)}"
                    " (different initial weights, inertia and dt handling: only the cost is compared)"
                )
                if (batch, frames) == pose_shape:
                    pose_steps = _pose_steps(pose_config, windows, _SEED.value + 1)
                    tuned, amortised = pose_steps["fine-tune"], pose_steps["amortise"]
                    tuned_losses = [float(tuned.step()["total"]) for _ in range(2)]
                    angles = [float(amortised.step()["rotation_loss_rad"]) for _ in range(2)]
                    for _ in range(2):
                        pose_steps["amortise-encoder"].step()
                    print(
                        f"pose-first (experiments/configs/pose.py): fine-tune {name} (time in "
                        f"{pose_config.model.time_unit}, {tuned.spec.rk4_substeps} RK4 substeps, encoder held {tuned.recipe.hold_encoder}, "
                        f"J held {tuned.recipe.hold_dynamics}) compiled in {tuned.compile_seconds:.1f} s, warm-up "
                        f"losses {np.round(tuned_losses, 4).tolist()}; amortise {amortised.batch_size} frames a step "
                        f"(from {AMORTISE_POOL} random frames) compiled in {amortised.compile_seconds:.1f} s, warm-up "
                        f"angles {np.round(angles, 3).tolist()} rad"
                    )
        seconds = {"so3jax": {}, "paper": {}, "fine-tune": {}, **{side: {} for side in AMORTISE_SIDES}}
        for index in range(_ROUNDS.value):
            for batch, frames in shapes:
                name = f"{batch}x{frames}"
                sides = ["so3jax", "paper"]
                if (batch, frames) == pose_shape:
                    sides = ["so3jax", "fine-tune", *AMORTISE_SIDES, "paper"]
                if index % 2:
                    sides.reverse()
                for side in sides:
                    if side == "so3jax":
                        timed = steps[name].time_steps(_STEPS.value)
                    elif side == "paper":
                        timed = worker.request(op="time", name=name, steps=_STEPS.value)["seconds"]
                    else:
                        timed = pose_steps[side].time_steps(_STEPS.value)
                    seconds[side].setdefault(name, []).append(timed)
        layer_seconds = time_layers(worker, spec.conv_impl, counts, _ROUNDS.value, _STEPS.value, _SEED.value)
    finally:
        worker.close()
    print(
        f"{_ROUNDS.value} rounds x {_STEPS.value} steps (or layer calls) a side and shape; load average (1 min) "
        f"{load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after, on {os.cpu_count()} CPUs"
    )
    if shapes:
        report(shapes, seconds)
    if pose_shape is not None:
        pose_report(pose_shape, pose_steps, seconds)
    if counts:
        layer_report(counts, layer_seconds)


if __name__ == "__main__":
    app.run(main)
