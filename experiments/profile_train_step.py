"""Where the training step's time goes: XLA's CPU thunks per layer, forward and backward.

    python -m experiments.profile_train_step [--shape=256x10] [--steps=2] [--top=30] \
        [--conv_impl=auto --pool_impl=auto --conv_chunk_size=-1]

A benchmark, not a test. It compiles the step that training runs
(`experiments.train_step_timing.training_spec`, the XLA flags of `experiments.xla_cpu`),
warms it up, traces ``--steps`` steps with `jax.profiler` and reads the trace back: every
thunk XLA's CPU runtime executed, by HLO instruction. Each instruction is attributed
through its ``op_name`` metadata to a layer (``Encoder/block_0/Conv3x3_1``,
``Decoder/BatchNorm_2``, ``dynamics`` for the ODE solve, ``rest`` for the loss,
optimiser and glue) and a direction (``bwd`` under JAX's transpose, else ``fwd``). Times
are thread-seconds (summed over XLA's worker threads) a step; ``share`` is of the total.

What the trace does not show: XLA's CPU convolutions (the forwards and the input
gradients of `so3jax.layers`' ``matmul_vjp``, which are ``lax`` convolutions) run as
Eigen tasks after their thunk has returned, so a convolution's row holds only its launch.
The last line says how much of the worker threads' time (their count x the wall time) the
traced thunks leave over: the convolutions' work and the threads' idle time together.
`experiments.benchmark_reference --layers` times each convolution alone.
"""

import collections
import glob
import re
import tempfile

from experiments import xla_cpu

# Before jax is imported: malloc on huge pages and XLA's training flags (experiments/xla_cpu.py).
xla_cpu.prepare_process(__name__)

import jax  # noqa: E402
from absl import app, flags  # noqa: E402

from experiments.train_step_timing import CompiledTrainStep, training_spec  # noqa: E402

_SHAPE = flags.DEFINE_string("shape", "256x10", "BATCHxFRAMES of the windows")
_STEPS = flags.DEFINE_integer("steps", 2, "traced steps")
_TOP = flags.DEFINE_integer("top", 30, "rows of the per-layer table")
_INSTRUCTIONS = flags.DEFINE_integer("instructions", 0, "also list this many costliest HLO instructions")
_CONV_IMPL = flags.DEFINE_enum("conv_impl", "auto", ["auto", "xla", "matmul_vjp"], "config.model.conv_impl")
_POOL_IMPL = flags.DEFINE_enum("pool_impl", "auto", ["auto", "xla", "mask_vjp"], "config.model.pool_impl")
_CHUNK = flags.DEFINE_integer("conv_chunk_size", -1, "config.model.conv_chunk_size (-1: the training default)")

_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*\S+.*?\s([\w\-]+)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_LAYER_PART = re.compile(r"^(block_\d+|Conv3x3_\d+|BatchNorm_\d+|Dense_\d+|MaxPool2x2_\d+|jit\(elu\)|rays)$")
_CONTAINERS = {"while", "call", "conditional", "async-start", "async-done"}


def layer_of(op_name: str) -> tuple[str, str]:
    """``(layer, "fwd" | "bwd")`` of an HLO instruction's ``op_name`` metadata."""
    direction = "bwd" if "transpose(" in op_name else "fwd"
    if "diffeqsolve" in op_name:
        return "dynamics", direction
    match = re.search(r"(Encoder|Decoder)\)*/(.*)", op_name)
    if not match:
        return "rest", direction
    parts = [part.replace("jit(elu)", "elu") for part in match.group(2).split("/") if _LAYER_PART.match(part)]
    return "/".join([match.group(1), *parts]), direction


def instruction_layers(hlo_text: str) -> tuple[dict[str, tuple[str, str] | None], dict[str, str]]:
    """HLO instruction name -> its layer and direction (None for a container: while, call), and -> its op_name."""
    layers, op_names = {}, {}
    for line in hlo_text.splitlines():
        match = _INSTRUCTION.match(line)
        if not match:
            continue
        name, opcode = match.groups()
        op_name = _OP_NAME.search(line)
        op_names[name] = f"{opcode} {op_name.group(1) if op_name else ''}"
        layers[name] = None if opcode in _CONTAINERS else layer_of(op_name.group(1) if op_name else "")
    return layers, op_names


def trace_seconds(trace_dir: str, layers: dict) -> tuple[dict[str, float], int]:
    """Summed thunk durations of a trace, by HLO instruction (containers left out), and how
    many of XLA's Eigen worker threads ran them."""
    path = sorted(glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True))[-1]
    totals, workers = collections.defaultdict(float), 0
    for plane in jax.profiler.ProfileData.from_file(path).planes:
        for line in plane.lines:
            if line.name == "python":
                continue
            workers += line.name.startswith("tf_XLAEigen")
            for event in line.events:
                if layers.get(event.name) is not None:
                    totals[event.name] += event.duration_ns * 1e-9
    return totals, workers


def main(argv):
    del argv
    batch, frames = (int(part) for part in _SHAPE.value.lower().split("x"))
    spec = training_spec(conv_impl=_CONV_IMPL.value, pool_impl=_POOL_IMPL.value, conv_chunk_size=_CHUNK.value)
    step = CompiledTrainStep(spec, jax.random.uniform(jax.random.key(1), (batch, frames, 28, 28, 3)))
    layers, op_names = instruction_layers(step.compiled.as_text())
    for _ in range(2):
        step.step()
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir):
            wall = sum(step.time_steps(_STEPS.value)) / _STEPS.value
        traced, workers = trace_seconds(trace_dir, layers)
        by_instruction = {name: seconds / _STEPS.value for name, seconds in traced.items()}
    totals = collections.defaultdict(float)
    for name, seconds in by_instruction.items():
        totals[layers[name]] += seconds
    total = sum(totals.values())
    print(
        f"jax {jax.__version__}, shape {_SHAPE.value}, conv {spec.conv_impl}, pool {spec.pool_impl}, "
        f"chunk {spec.conv_chunk_size}; wall {wall:.3f} s a step (traced), thunks {total:.3f} thread-s a step"
    )
    by_layer = collections.defaultdict(dict)
    for (layer, direction), seconds in totals.items():
        by_layer[layer][direction] = seconds
    rows = sorted(by_layer.items(), key=lambda item: -sum(item[1].values()))
    print(f"{'layer':40s} {'fwd s':>8s} {'bwd s':>8s} {'share':>6s}")
    for layer, seconds in rows[: _TOP.value]:
        fwd, bwd = seconds.get("fwd", 0.0), seconds.get("bwd", 0.0)
        print(f"{layer:40s} {fwd:8.3f} {bwd:8.3f} {(fwd + bwd) / total:6.1%}")
    for network in ("Encoder", "Decoder", "dynamics", "rest"):
        part = sum(s for (layer, _), s in totals.items() if layer.split("/")[0] == network)
        print(f"{network}: {part:.3f} thread-s ({part / total:.1%})")
    convolutions = sum(op_name.startswith("convolution ") for op_name in op_names.values())
    print(
        f"untraced: {workers} worker threads x {wall:.3f} s wall = {workers * wall:.3f} thread-s, of which the "
        f"thunks above {total:.3f}; the other {workers * wall - total:.3f} thread-s hold the work of the "
        f"{convolutions} convolution instructions (XLA's CPU convolutions run as Eigen tasks after their thunk "
        "returns, so their rows show only the launch) and the threads' idle time"
    )
    costliest = sorted(by_instruction.items(), key=lambda item: -item[1])[: _INSTRUCTIONS.value]
    for name, seconds in costliest:
        print(f"{seconds:8.3f} s {name:28s} {op_names[name][-110:]}")


if __name__ == "__main__":
    app.run(main)
