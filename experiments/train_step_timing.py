"""The train step as training builds it, compiled and timed: shared by the benchmarks.

No flags and no XLA set-up here: the entry points (`experiments.benchmark_train_step`,
`experiments.benchmark_reference`, `experiments.benchmark_variants`,
`experiments.profile_train_step`) call `experiments.xla_cpu.add_training_flags` before
importing jax, as `experiments.run` does.
"""

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.configs import default
from so3jax import data, model, train, train_step

# Encoder (in, out, output side) and mirror decoder convolutions at 28 x 28.
_ENCODER_CONVS = ((3, 16, 26), (16, 16, 24), (16, 32, 10), (32, 32, 8))
_MIRROR_CONVS = ((32, 32, 10), (32, 16, 12), (16, 16, 26), (16, 3, 28))


def training_spec(
    *, decoder_kind: str = "mirror", conv_impl: str = "auto", pool_impl: str = "auto", conv_chunk_size: int = -1
) -> model.ModelSpec:
    """The model spec `experiments.run` builds from the default config on 28 x 28 frames at dt = 1e-3.

    Args:
      decoder_kind, conv_impl, pool_impl, conv_chunk_size: the config fields of the same
        names under ``config.model`` (``"auto"`` and -1 resolve for the backend, as in training).

    Returns:
      The `so3jax.model.ModelSpec`.
    """
    config = default.get_config()
    config.model.decoder_kind = decoder_kind
    config.model.conv_impl, config.model.pool_impl = conv_impl, pool_impl
    config.model.conv_chunk_size = conv_chunk_size
    # Only the image size and dt of a dataset enter the spec.
    stand_in = data.RigidBodyDataset(
        images=np.zeros((1, 1, 28, 28, 3), np.uint8), rotations=np.zeros((1, 1, 3, 3)),
        angular_momentum=np.zeros((1, 1, 3)), metadata={"dt": 1e-3},
    )  # fmt: skip
    return train.model_spec_from_config(config, stand_in)


def conv_gflop_per_step(spec: model.ModelSpec, batch_size: int, seq_len: int) -> float:
    """Forward + input-gradient + kernel-gradient FLOPs of the step's convolutions (mirror decoder), or NaN."""
    if spec.decoder_kind != "mirror" or spec.image_size != 28:
        return float("nan")
    per_image = lambda convs: sum(2.0 * side * side * 9 * cin * cout for cin, cout, side in convs)  # noqa: E731
    decoded = batch_size * (2 * seq_len - 1)  # reconstructions and predictions (t >= 1)
    return 3 * (batch_size * seq_len * per_image(_ENCODER_CONVS) + decoded * per_image(_MIRROR_CONVS)) / 1e9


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


class CompiledTrainStep:
    """A compiled train step of the default recipe on one fixed batch of windows.

    Attributes:
      compile_seconds: wall time of ``lower(...).compile()``.
    """

    def __init__(self, spec: model.ModelSpec, windows: jax.Array):
        recipe = train_step.Recipe()
        optimizer = train_step.make_optimizer(recipe)
        self.state = train_step.init_train_state(spec, optimizer, key=jax.random.key(0))
        self.windows = windows
        step = jax.jit(train_step.make_train_step(spec, optimizer, recipe), donate_argnums=(0,))
        start = time.perf_counter()
        self.compiled = step.lower(self.state, windows, jax.random.key(0)).compile()
        self.compile_seconds = time.perf_counter() - start
        self.index = 0

    def step(self) -> dict:
        """Runs one step to completion; returns its metrics (on the device)."""
        self.state, metrics = self.compiled(self.state, self.windows, jax.random.key(self.index))
        self.index += 1
        jax.block_until_ready((self.state, metrics))
        return metrics

    def time_steps(self, count: int) -> list[float]:
        """Wall seconds of ``count`` steps, one by one."""
        times = []
        for _ in range(count):
            begin = time.perf_counter()
            self.step()
            times.append(time.perf_counter() - begin)
        return times
