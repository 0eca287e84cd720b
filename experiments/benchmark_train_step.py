"""Times the jitted train step: images/s next to its FLOP count and the machine's matmul rate.

    python -m experiments.benchmark_train_step [--batch_sizes=256,32] [--seq_len=10] \
        [--decoder_kind=mirror] [--repeats=5]

A benchmark, not a test: for each batch size it compiles the step, runs two warm-up
steps, then times ``--repeats`` steps one by one (each ended with ``block_until_ready``)
and prints the median. "Images" are window frames: a step of batch B and window tau
encodes B * tau frames (and decodes B * (2 tau - 1)). FLOPs are XLA's cost analysis of
the compiled step; the matmul rate is a float32 1024^3 ``jnp.dot``, as a yardstick of
what the machine can do. Set XLA_FLAGS in the environment before running to compare
XLA options.
"""

import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from so3jax import model, train_step
from so3jax.networks import DECODER_KINDS

_BATCH_SIZES = flags.DEFINE_list("batch_sizes", ["256", "32"], "batch sizes to time")
_SEQ_LEN = flags.DEFINE_integer("seq_len", 10, "window length")
_DECODER_KIND = flags.DEFINE_enum("decoder_kind", "mirror", list(DECODER_KINDS), "decoder variant")
_REPEATS = flags.DEFINE_integer("repeats", 5, "timed steps per batch size")
_CONV_IMPL = flags.DEFINE_enum("conv_impl", "xla", ["xla", "matmul_vjp"], "so3jax.layers convolution implementation")
_CHUNK = flags.DEFINE_integer("conv_chunk_size", 0, "images per chunk of the convolution blocks (0: none)")
_POOL_IMPL = flags.DEFINE_enum("pool_impl", "xla", ["xla", "mask_vjp"], "so3jax.layers max-pool implementation")


def matmul_gflops(size: int = 1024, repeats: int = 10) -> float:
    """Median float32 GFLOP/s of a square matmul on the default device."""
    a = jax.random.normal(jax.random.key(0), (size, size), jnp.float32)
    matmul = jax.jit(jnp.dot)
    matmul(a, a).block_until_ready()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        matmul(a, a).block_until_ready()
        times.append(time.perf_counter() - start)
    return 2 * size**3 / statistics.median(times) / 1e9


def time_train_step(batch_size: int, seq_len: int, spec: model.ModelSpec, repeats: int) -> dict:
    """Compiles and times one train step configuration."""
    recipe = train_step.Recipe()
    optimizer = train_step.make_optimizer(recipe)
    state = train_step.init_train_state(spec, optimizer, key=jax.random.key(0))
    batch = jax.random.uniform(jax.random.key(1), (batch_size, seq_len, 28, 28, 3))
    step = jax.jit(train_step.make_train_step(spec, optimizer, recipe), donate_argnums=(0,))
    start = time.perf_counter()
    compiled = step.lower(state, batch, jax.random.key(0)).compile()
    compile_seconds = time.perf_counter() - start
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    for index in range(2):
        state, metrics = compiled(state, batch, jax.random.key(index))
    jax.block_until_ready(metrics)
    times = []
    for index in range(repeats):
        begin = time.perf_counter()
        state, metrics = compiled(state, batch, jax.random.key(index))
        jax.block_until_ready((state, metrics))
        times.append(time.perf_counter() - begin)
    median = statistics.median(times)
    return {
        "batch": batch_size, "compile_s": compile_seconds, "step_s": median,
        "images_per_s": batch_size * seq_len / median, "gflop_per_step": flops / 1e9,
        "achieved_gflops": flops / median / 1e9, "spread": (min(times), max(times)),
    }  # fmt: skip


def main(argv):
    del argv
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} x{jax.device_count()}; "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; decoder {_DECODER_KIND.value}, "
          f"conv {_CONV_IMPL.value}, pool {_POOL_IMPL.value}, chunk {_CHUNK.value}")  # fmt: skip
    print(f"float32 matmul 1024^3: {matmul_gflops():.1f} GFLOP/s")
    print(
        f"{'batch':>6s} {'compile s':>10s} {'step s':>8s} {'images/s':>9s} {'GFLOP/step':>11s} {'GFLOP/s':>8s}  min-max s"
    )
    for batch_size in (int(b) for b in _BATCH_SIZES.value):
        spec = model.ModelSpec(
            decoder_kind=_DECODER_KIND.value, conv_impl=_CONV_IMPL.value, pool_impl=_POOL_IMPL.value,
            conv_chunk_size=_CHUNK.value,
        )  # fmt: skip
        r = time_train_step(batch_size, _SEQ_LEN.value, spec, _REPEATS.value)
        print(
            f"{r['batch']:6d} {r['compile_s']:10.1f} {r['step_s']:8.3f} {r['images_per_s']:9.1f} "
            f"{r['gflop_per_step']:11.2f} {r['achieved_gflops']:8.1f}  {np.round(r['spread'], 3).tolist()}"
        )


if __name__ == "__main__":
    app.run(main)
