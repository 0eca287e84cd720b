"""Train-step variants (XLA flags, layer implementations, chunk sizes) timed in interleaved rounds.

    python -m experiments.benchmark_variants --shape=256x10 --rounds=4 --steps=2 \
        --variant="training" \
        --variant="ynn conv;xla_flags=--xla_cpu_experimental_ynn_fusion_type=dot,individual_convolution;conv_impl=xla"

A benchmark, not a test. Each ``--variant`` is ``LABEL[;KEY=VALUE...]`` with keys
``xla_flags`` (the whole ``XLA_FLAGS`` of that variant; without it, `experiments.xla_cpu`'s
training flags), ``conv_impl``, ``pool_impl``, ``chunk`` (``config.model`` fields; without
them, the training defaults), ``decoder`` (``config.model.decoder_kind``), ``decoder_hidden`` (two widths, ``256,512``),
``config`` (a config of ``experiments/configs`` with its argument, e.g. ``pose:nu_cube``:
the step training builds from it, `experiments.train_step_timing.CompiledTrainStep.from_config`,
here the pose-first fine-tuning step; the model fields above then apply on top of it), ``env`` (``NAME=VALUE`` pairs separated by
spaces, set in that child's environment, e.g. ``env=GLIBC_TUNABLES=glibc.malloc.hugetlb=1``)
and ``tree`` (a
checkout of another so3jax version, e.g. a ``git worktree`` of the commit before a change,
that the child runs from: before/after timings of the same step). XLA reads
its flags once a process, so every variant is a child process that compiles the training
step of `experiments.train_step_timing.training_spec` on the same random windows and
waits; each round then asks every child in turn (the order rotates) for ``--steps`` timed
steps, so a change of load on a shared machine hits every variant alike. Printed per
variant: median step, images/s, speed over the first variant (median of the per-round
ratios), the process's minor page faults and kernel (system) CPU seconds a timed step,
and the largest relative difference of its first step's loss terms and gradient
norm from the first variant's (the same mathematics up to float rounding).
"""

import json
import os
import statistics
import subprocess
import sys

from absl import app, flags

_SHAPE = flags.DEFINE_string("shape", "256x10", "BATCHxFRAMES of the windows")
_VARIANTS = flags.DEFINE_multi_string("variant", ["training"], "LABEL[;KEY=VALUE...] (module docstring)")
_ROUNDS = flags.DEFINE_integer("rounds", 4, "interleaved rounds")
_STEPS = flags.DEFINE_integer("steps", 2, "timed steps a variant and round")
_WORKER = flags.DEFINE_string("worker", "", "internal: run as the child of this JSON variant")

_KEYS = ("xla_flags", "conv_impl", "pool_impl", "chunk", "decoder", "decoder_hidden", "config", "env", "tree")


def parse_variant(text: str) -> dict:
    """``"LABEL;key=value;..."`` -> ``{"label": LABEL, key: value}``; a usage error names a bad key."""
    label, *fields = text.split(";")
    variant = {"label": label.strip() or "unnamed"}
    for field in fields:
        key, sep, value = field.partition("=")
        if not sep or key.strip() not in _KEYS:
            raise app.UsageError(f"--variant {text!r}: {field!r} is not KEY=VALUE with KEY one of {_KEYS}")
        variant[key.strip()] = value.strip()
    if "decoder_hidden" in variant:
        variant["decoder_hidden"] = _decoder_hidden(text, variant["decoder_hidden"])
    if "config" in variant:
        load_config(variant["config"], text)
    for pair in variant.get("env", "").split():
        if not pair.partition("=")[0] or "=" not in pair:
            raise app.UsageError(f"--variant {text!r}: env pair {pair!r} is not NAME=VALUE")
    return variant


def _decoder_hidden(text: str, value: str) -> list[int]:
    try:
        widths = [int(part) for part in value.split(",")]
    except ValueError:
        widths = []
    if len(widths) != 2 or min(widths) < 1:
        raise app.UsageError(f"--variant {text!r}: decoder_hidden={value!r} is not two positive widths, e.g. 256,512")
    return widths


def load_config(name: str, text: str = ""):
    """``"pose:nu_cube"`` -> ``experiments.configs.pose.get_config("nu_cube")``; a usage error names a bad one."""
    import importlib

    module, _, argument = name.partition(":")
    try:
        config_module = importlib.import_module(f"experiments.configs.{module}")
    except ImportError:
        raise app.UsageError(f"--variant {text!r}: config={name!r}: no experiments/configs/{module}.py") from None
    return config_module.get_config(argument) if argument else config_module.get_config()


def parse_shape(text: str) -> tuple[int, int]:
    """``"256x10"`` -> ``(256, 10)``; a usage error names ``--shape`` otherwise."""
    try:
        batch, frames = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise app.UsageError(f"--shape: {text!r} is not BATCHxFRAMES, e.g. 256x10") from None
    if batch < 1 or frames < 3:
        raise app.UsageError(f"--shape: {text!r} needs a batch >= 1 and >= 3 frames")
    return batch, frames


def worker(variant: dict, batch: int, frames: int) -> None:
    """The child: compiles the step, reports its first metrics, then times steps on request."""
    import resource

    from experiments import xla_cpu

    xla_cpu.add_training_flags()
    import jax
    import numpy as np

    from experiments.train_step_timing import CompiledTrainStep, training_spec

    windows = jax.numpy.asarray(np.random.default_rng(0).uniform(size=(batch, frames, 28, 28, 3)).astype(np.float32))
    # The config.model fields the variant sets (training_spec takes the same names).
    fields = {"decoder_kind": "decoder", "conv_impl": "conv_impl", "pool_impl": "pool_impl",
              "conv_chunk_size": "chunk", "decoder_hidden": "decoder_hidden"}  # fmt: skip
    convert = {"conv_chunk_size": int, "decoder_hidden": tuple}
    given = {field: convert.get(field, str)(variant[key]) for field, key in fields.items() if key in variant}
    if "config" in variant:
        config = load_config(variant["config"])
        config.model.update(given)
        step = CompiledTrainStep.from_config(config, windows)
    else:
        step = CompiledTrainStep(training_spec(**given), windows)
    spec = step.spec
    metrics = jax.device_get(step.step())
    step.step()
    first = {name: float(metrics[name]) for name in ("total", "ae", "dyn", "latent_rotation", "grad_norm")}
    print(json.dumps({"metrics": first, "xla_flags": os.environ.get("XLA_FLAGS", ""), "spec": str(spec)}), flush=True)
    for line in sys.stdin:
        before = resource.getrusage(resource.RUSAGE_SELF)
        seconds = step.time_steps(int(line))
        after = resource.getrusage(resource.RUSAGE_SELF)
        usage = {"faults": after.ru_minflt - before.ru_minflt, "system_s": after.ru_stime - before.ru_stime}
        print(json.dumps({"seconds": seconds, **usage}), flush=True)


def _reply(process: subprocess.Popen, variant: dict) -> dict:
    """A child's next JSON line; names the variant when the child has exited (its error is above)."""
    line = process.stdout.readline()
    if not line:
        raise SystemExit(
            f"--variant {variant['label']!r}: its child process exited (code {process.wait()}); its error is "
            "above (an XLA flag this jax does not know, or a value it does not take, ends it at start-up)"
        )
    return json.loads(line)


def main(argv):
    del argv
    batch, frames = parse_shape(_SHAPE.value)
    if _WORKER.value:
        worker(json.loads(_WORKER.value), batch, frames)
        return
    from experiments import xla_cpu

    # The children inherit malloc on huge pages, as training runs (experiments/xla_cpu.py);
    # env=GLIBC_TUNABLES= is a variant without.
    xla_cpu.restart_with_huge_pages()
    variants = [parse_variant(text) for text in _VARIANTS.value]
    children = []
    for variant in variants:
        env = dict(os.environ)
        if "xla_flags" in variant:
            env["XLA_FLAGS"], env["SO3JAX_NO_YNN"] = variant["xla_flags"], "1"
        env.update(pair.partition("=")[::2] for pair in variant.get("env", "").split())
        argv = [sys.executable, "-m", "experiments.benchmark_variants", f"--shape={_SHAPE.value}"]
        argv.append(f"--worker={json.dumps(variant)}")
        cwd = variant.get("tree")
        if cwd:
            if not os.path.isfile(os.path.join(cwd, "so3jax", "train_step.py")):
                raise app.UsageError(f"--variant {variant['label']!r}: tree={cwd} is not an so3jax checkout")
            env["PYTHONPATH"] = os.path.abspath(cwd)
        process = subprocess.Popen(
            argv, env=env, cwd=cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )  # fmt: skip
        info = _reply(process, variant)  # one compile at a time: no contention between them
        children.append((variant, process, info))
        print(f"{variant['label']}: XLA_FLAGS={info['xla_flags']!r}; {info['spec']}", flush=True)
    replies = [[] for _ in children]
    for index in range(_ROUNDS.value):
        order = list(range(len(children)))
        order = order[index % len(order) :] + order[: index % len(order)]
        for i in order:
            _, process, _ = children[i]
            process.stdin.write(f"{_STEPS.value}\n")
            process.stdin.flush()
            replies[i].append(_reply(process, children[i][0]))
    for _, process, _ in children:
        process.stdin.close()
        process.wait()
    import jax  # only for the version: the parent compiles nothing

    print(
        f"jax {jax.__version__}, shape {_SHAPE.value}, {_ROUNDS.value} rounds x {_STEPS.value} steps, "
        f"load average (1 min) {os.getloadavg()[0]:.1f} at the end, {os.cpu_count()} CPUs"
    )
    print(
        f"{'variant':40s} {'step s':>8s} {'img/s':>8s} {'x first':>8s} {'faults':>9s} {'sys s':>7s} "
        f"{'max rel. diff of metrics':>25s}"
    )
    timed_steps = _ROUNDS.value * _STEPS.value
    seconds = [[reply["seconds"] for reply in rounds] for rounds in replies]
    base_metrics = children[0][2]["metrics"]
    for (variant, _, info), rounds, usage in zip(children, seconds, replies, strict=True):
        median = statistics.median(t for r in rounds for t in r)
        speedup = statistics.median(
            statistics.median(b) / statistics.median(r) for b, r in zip(seconds[0], rounds, strict=True)
        )
        diff = max(
            abs(info["metrics"][k] - v) / max(abs(v), 1e-30) for k, v in base_metrics.items() if v == v
        )  # fmt: skip
        faults = sum(reply["faults"] for reply in usage) / timed_steps
        system = sum(reply["system_s"] for reply in usage) / timed_steps
        print(
            f"{variant['label']:40s} {median:8.3f} {batch * frames / median:8.1f} {speedup:8.2f} "
            f"{faults:9.0f} {system:7.3f} {diff:25.2e}"
        )


if __name__ == "__main__":
    app.run(main)
