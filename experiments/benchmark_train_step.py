"""Times the jitted train step that training runs: images/s next to its FLOPs and the matmul rate.

    python -m experiments.benchmark_train_step [--batch_sizes=256,32] [--seq_len=10] \
        [--decoder_kind=mirror] [--repeats=5] [--conv_impl=auto --pool_impl=auto --conv_chunk_size=-1]

A benchmark, not a test. The step is built as `experiments.run` builds it: the model spec
and recipe of ``experiments/configs/default.py`` through `so3jax.train.model_spec_from_config`
(so ``"auto"`` layers and chunking resolve as in training: the custom CPU gradients and
chunks of `so3jax.train.CPU_CONV_CHUNK_SIZE` on CPU, plain XLA on GPU), and the XLA CPU
flags of `experiments.xla_cpu` (``SO3JAX_NO_YNN=1`` leaves the YNN flag out, as for
training). The flags override single fields. For each batch size it compiles the step,
runs two warm-up steps, then times ``--repeats`` steps one by one (each ended with
``block_until_ready``) and prints the median. "Images" are window frames: a step of
batch B and window tau encodes B * tau frames (and decodes B * (2 tau - 1)).

``conv GFLOP`` counts the convolutions' multiply-adds x 2 x 3 (forward, input gradient,
kernel gradient) from their shapes; XLA's own cost analysis counts a scanned (chunked)
body once, so it undercounts chunked steps and is not shown. The matmul rate is a
float32 1024^3 ``jnp.dot``, as a yardstick of what the machine can do.
"""

from experiments import xla_cpu

# Before jax is imported: malloc on huge pages and XLA's training flags (experiments/xla_cpu.py).
xla_cpu.prepare_process(__name__)

import os  # noqa: E402
import statistics  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from experiments.train_step_timing import (  # noqa: E402
    CompiledTrainStep,
    conv_gflop_per_step,
    matmul_gflops,
    training_spec,
)
from so3jax import model  # noqa: E402
from so3jax.networks import DECODER_KINDS  # noqa: E402

_BATCH_SIZES = flags.DEFINE_list("batch_sizes", ["256", "32"], "batch sizes to time")
_SEQ_LEN = flags.DEFINE_integer("seq_len", 10, "window length")
_DECODER_KIND = flags.DEFINE_enum("decoder_kind", "mirror", list(DECODER_KINDS), "decoder variant")
_REPEATS = flags.DEFINE_integer("repeats", 5, "timed steps per batch size")
_CONV_IMPL = flags.DEFINE_enum("conv_impl", "auto", ["auto", "xla", "matmul_vjp"], "config.model.conv_impl")
_CHUNK = flags.DEFINE_integer("conv_chunk_size", -1, "config.model.conv_chunk_size (-1: the training default)")
_POOL_IMPL = flags.DEFINE_enum("pool_impl", "auto", ["auto", "xla", "mask_vjp"], "config.model.pool_impl")


def time_train_step(batch_size: int, seq_len: int, spec: model.ModelSpec, repeats: int) -> dict:
    """Compiles and times one train step configuration on uniform random windows."""
    windows = jax.random.uniform(jax.random.key(1), (batch_size, seq_len, 28, 28, 3))
    step = CompiledTrainStep(spec, windows)
    for _ in range(2):
        step.step()
    times = step.time_steps(repeats)
    median = statistics.median(times)
    flops = conv_gflop_per_step(spec, batch_size, seq_len)
    return {
        "batch": batch_size, "compile_s": step.compile_seconds, "step_s": median,
        "images_per_s": batch_size * seq_len / median, "conv_gflop_per_step": flops,
        "achieved_gflops": flops / median, "spread": (min(times), max(times)),
    }  # fmt: skip


def main(argv):
    del argv
    spec = training_spec(
        decoder_kind=_DECODER_KIND.value, conv_impl=_CONV_IMPL.value, pool_impl=_POOL_IMPL.value,
        conv_chunk_size=_CHUNK.value,
    )  # fmt: skip
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} x{jax.device_count()}, "
          f"{len(os.sched_getaffinity(0))} cores, load average {os.getloadavg()[0]:.1f}; "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; decoder {spec.decoder_kind}, "
          f"conv {spec.conv_impl}, pool {spec.pool_impl}, chunk {spec.conv_chunk_size}")  # fmt: skip
    print(f"float32 matmul 1024^3: {matmul_gflops():.1f} GFLOP/s")
    print(
        f"{'batch':>6s} {'compile s':>10s} {'step s':>8s} {'images/s':>9s} {'conv GFLOP':>11s} {'GFLOP/s':>8s}  min-max s"
    )
    for batch_size in (int(b) for b in _BATCH_SIZES.value):
        r = time_train_step(batch_size, _SEQ_LEN.value, spec, _REPEATS.value)
        print(
            f"{r['batch']:6d} {r['compile_s']:10.1f} {r['step_s']:8.3f} {r['images_per_s']:9.1f} "
            f"{r['conv_gflop_per_step']:11.2f} {r['achieved_gflops']:8.1f}  {np.round(r['spread'], 3).tolist()}"
        )


if __name__ == "__main__":
    app.run(main)
