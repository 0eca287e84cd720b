"""The train step as training builds it, compiled and timed: shared by the benchmarks.

`CompiledTrainStep` is the paper-architecture step (`so3jax.train_step.make_train_step`)
on the default recipe, or, through `CompiledTrainStep.from_config`, on any config's spec
and recipe (`experiments/configs/pose.py`: the pose-first fine-tuning step).
`CompiledAmortiseStep` is the pose-first amortise step
(`so3jax.pose_init.make_amortise_step`, the step `so3jax.pose_init.amortise` trains with).
`CONV_LAYERS` are the architecture's eight convolutions and `JaxConvLayer` one of them
alone, its forward and its backward jitted apart (`experiments.benchmark_reference --layers`).

No flags and no XLA set-up here: the entry points (`experiments.benchmark_train_step`,
`experiments.benchmark_reference`, `experiments.benchmark_variants`,
`experiments.profile_train_step`) call `experiments.xla_cpu.add_training_flags` before
importing jax, as `experiments.run` does.
"""

import dataclasses
import functools
import statistics
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from experiments.configs import default
from so3jax import data, layers, model, networks, pose_init, train, train_step

# Encoder (in, out, output side) and mirror decoder convolutions at 28 x 28.
_ENCODER_CONVS = ((3, 16, 26), (16, 16, 24), (16, 32, 10), (32, 32, 8))
_MIRROR_CONVS = ((32, 32, 10), (32, 16, 12), (16, 16, 26), (16, 3, 28))


def stand_in_dataset(image_size: int = 28, dt: float = 1e-3) -> data.RigidBodyDataset:
    """A one-frame dataset of ``image_size`` frames at ``dt``: only these two enter a model spec."""
    return data.RigidBodyDataset(
        images=np.zeros((1, 1, image_size, image_size, 3), np.uint8), rotations=np.zeros((1, 1, 3, 3)),
        angular_momentum=np.zeros((1, 1, 3)), metadata={"dt": dt},
    )  # fmt: skip


def training_spec(
    *,
    decoder_kind: str = "mirror",
    conv_impl: str = "auto",
    pool_impl: str = "auto",
    conv_chunk_size: int = -1,
    decoder_hidden: tuple[int, int] = networks.PAPER_DECODER_HIDDEN,
) -> model.ModelSpec:
    """The model spec `experiments.run` builds from the default config on 28 x 28 frames at dt = 1e-3.

    Args:
      decoder_kind, conv_impl, pool_impl, conv_chunk_size, decoder_hidden: the config fields
        of the same names under ``config.model`` (``"auto"`` and -1 resolve for the backend,
        as in training).

    Returns:
      The `so3jax.model.ModelSpec`.
    """
    config = default.get_config()
    config.model.decoder_kind = decoder_kind
    config.model.conv_impl, config.model.pool_impl = conv_impl, pool_impl
    config.model.conv_chunk_size = conv_chunk_size
    config.model.decoder_hidden = tuple(decoder_hidden)
    return train.model_spec_from_config(config, stand_in_dataset())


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


class _TimedSteps:
    """`time_steps` over a subclass's ``step()``, which runs one step to completion."""

    def step(self) -> dict:
        raise NotImplementedError

    def time_steps(self, count: int) -> list[float]:
        """Wall seconds of ``count`` steps, one by one."""
        times = []
        for _ in range(count):
            begin = time.perf_counter()
            self.step()
            times.append(time.perf_counter() - begin)
        return times


class CompiledTrainStep(_TimedSteps):
    """A compiled train step on one fixed batch of windows: the default recipe, or a config's.

    Attributes:
      spec: the model spec.
      recipe: the recipe the optimiser and the loss weights come from.
      state: the train state (donated to each step, replaced by its result).
      compile_seconds: wall time of ``lower(...).compile()``.
    """

    def __init__(self, spec: model.ModelSpec, windows: jax.Array, recipe: train_step.Recipe | None = None):
        """Builds the state and compiles the step.

        Args:
          spec: the model spec.
          windows: ``(B, T, H, W, 3)`` float frames in [0, 1], the batch of every step.
          recipe: the recipe; `so3jax.train_step.Recipe`'s defaults when None.
        """
        self.spec = spec
        self.recipe = train_step.Recipe() if recipe is None else recipe
        optimizer = train_step.make_optimizer(self.recipe)
        # Jitted, as training makes it (an eager init runs every layer op by op: seconds).
        self.state = jax.jit(lambda key: train_step.init_train_state(spec, optimizer, key=key))(jax.random.key(0))
        self.windows = windows
        step = jax.jit(train_step.make_train_step(spec, optimizer, self.recipe), donate_argnums=(0,))
        start = time.perf_counter()
        self.compiled = step.lower(self.state, windows, jax.random.key(0)).compile()
        self.compile_seconds = time.perf_counter() - start
        self.index = 0

    @classmethod
    def from_config(
        cls, config: ml_collections.ConfigDict, windows: jax.Array, *, dt: float = 1e-3
    ) -> "CompiledTrainStep":
        """The step `so3jax.train.train_and_evaluate` builds from ``config``, on ``windows``.

        The spec is `so3jax.train.model_spec_from_config` on frames of the windows' size
        at ``dt`` (unused when ``config.model.time_unit`` is ``"frames"``), the recipe
        `so3jax.train.recipe_from_config` with ``config.training.num_steps`` steps: with
        `experiments/configs/pose.py` that is the pose-first fine-tuning step, time in
        frames, four RK4 substeps, the encoder and ``J`` held (``optax.set_to_zero``).
        The state starts from freshly initialised variables, not from a pose-first start:
        the same shapes, so the same cost.

        Args:
          config: a training config (``config.training.num_steps`` must be positive).
          windows: ``(B, T, H, W, 3)`` float frames in [0, 1].
          dt: the stand-in dataset's frame interval.

        Returns:
          The compiled step.
        """
        total_steps = int(config.training.num_steps)
        if total_steps <= 0:
            raise ValueError(f"config.training.num_steps must be positive to time its recipe, got {total_steps}")
        spec = train.model_spec_from_config(config, stand_in_dataset(int(windows.shape[2]), dt))
        return cls(spec, windows, train.recipe_from_config(config, total_steps))

    def step(self) -> dict:
        """Runs one step to completion; returns its metrics (on the device)."""
        self.state, metrics = self.compiled(self.state, self.windows, jax.random.key(self.index))
        self.index += 1
        jax.block_until_ready((self.state, metrics))
        return metrics


class CompiledAmortiseStep(_TimedSteps):
    """The pose-first amortise step (`so3jax.pose_init.make_amortise_step`) of a config, compiled.

    The step `so3jax.pose_init.amortise` runs: ``config.pose_init.amortise_batch`` frames
    drawn from ``frames``, each encoded (and regressed onto its rotation) and decoded
    from its rotation, then one Adam update of the encoder and the decoder; with
    ``encoder_only``, the step of the encoder's phase alone (regression and its update
    only, `so3jax.pose_init.AmortiseStep.encoder_step`). The model
    spec and the stage's sizes come from ``config`` as in training
    (`so3jax.train.model_spec_from_config`, `so3jax.train.pose_init_spec_from_config`);
    the variables are freshly initialised (same shapes, so the same cost).

    Attributes:
      spec: the model spec.
      pose_spec: the stage sizes.
      encoder_only: whether this is the encoder's phase alone.
      compile_seconds: wall time of ``lower(...).compile()``.
    """

    def __init__(
        self,
        config: ml_collections.ConfigDict,
        frames: np.ndarray,
        targets: np.ndarray,
        *,
        dt: float = 1e-3,
        encoder_only: bool = False,
    ):
        """Builds the step and compiles it.

        Args:
          config: a training config with a ``pose_init`` section.
          frames: ``(n, H, W, 3)`` uint8 frames to draw batches from.
          targets: ``(n, 3, 3)`` their rotations.
          dt: the stand-in dataset's frame interval (unused with time in frames).
          encoder_only: time the encoder's phase alone.
        """
        self.spec = train.model_spec_from_config(config, stand_in_dataset(int(frames.shape[1]), dt))
        self.pose_spec = train.pose_init_spec_from_config(config)
        variables = jax.jit(lambda key: model.init_variables(self.spec, key=key))(jax.random.key(0))
        # One trajectory of the n frames (a context encoder stacks each with those before it).
        self.amortise = pose_init.make_amortise_step(self.pose_spec, self.spec, variables, frames[None], targets[None])
        self.params, self.batch_stats, self.opt_state = self.amortise.start(variables)
        self.encoder_only = encoder_only
        start = time.perf_counter()
        step = self.amortise.encoder_step if encoder_only else self.amortise.step
        self.compiled = step.lower(self.params, self.batch_stats, self.opt_state, jax.random.key(0)).compile()
        self.compile_seconds = time.perf_counter() - start
        self.index = 0

    @property
    def batch_size(self) -> int:
        """Frames a step (each encoded once and decoded once)."""
        return self.pose_spec.amortise_batch

    def step(self) -> dict:
        """Runs one step to completion; returns ``{"rotation_loss_rad", "reconstruction_mse"}`` (on the device).

        The encoder's phase returns ``{"rotation_loss_rad"}`` alone.
        """
        self.params, self.batch_stats, self.opt_state, angle, *mse = self.compiled(
            self.params, self.batch_stats, self.opt_state, jax.random.key(self.index)
        )
        self.index += 1
        jax.block_until_ready((self.params, self.batch_stats, self.opt_state))
        return {"rotation_loss_rad": angle, **({"reconstruction_mse": mse[0]} if mse else {})}


@dataclasses.dataclass(frozen=True)
class ConvLayer:
    """One convolution of the paper's architecture at 28 x 28, as each side computes it.

    so3jax's decoder convolves the nearest-2x upsampling of a block's input in one
    polyphase operation (`so3jax.layers.upsample_conv2d`) where the paper max-unpools and
    then runs a ``ConvTranspose2d``: with ``upsample`` the paper's side is timed on the
    unpooled input (twice the side; the unpooling itself is left out).

    Attributes:
      name: the layer's path in so3jax's networks.
      cin, cout: channels in and out.
      side: so3jax's input side.
      padding: ``"VALID"`` (the encoder's ``Conv2d``) or ``"FULL"`` (the decoder's stride-1
        ``ConvTranspose2d``).
      upsample: so3jax convolves the nearest-2x upsampling of its input.
      input_grad: the backward pass computes the input's gradient (not for the first
        encoder layer: training never differentiates the images).
    """

    name: str
    cin: int
    cout: int
    side: int
    padding: str
    upsample: bool = False
    input_grad: bool = True

    def worker_request(self) -> dict:
        """The paper's layer, for the torch worker's ``layer`` request."""
        side = 2 * self.side if self.upsample else self.side
        return {
            "transposed": self.padding == "FULL", "cin": self.cin, "cout": self.cout, "side": side,
            "input_grad": self.input_grad,
        }  # fmt: skip


CONV_LAYERS = (
    ConvLayer("Encoder/block_0/Conv3x3_0", 3, 16, 28, "VALID", input_grad=False),
    ConvLayer("Encoder/block_0/Conv3x3_1", 16, 16, 26, "VALID"),
    ConvLayer("Encoder/block_1/Conv3x3_0", 16, 32, 12, "VALID"),
    ConvLayer("Encoder/block_1/Conv3x3_1", 32, 32, 10, "VALID"),
    ConvLayer("Decoder/block_0/Conv3x3_0", 32, 32, 4, "FULL", upsample=True),
    ConvLayer("Decoder/block_0/Conv3x3_1", 32, 16, 10, "FULL"),
    ConvLayer("Decoder/block_1/Conv3x3_0", 16, 16, 12, "FULL", upsample=True),
    ConvLayer("Decoder/block_1/Conv3x3_1", 16, 3, 26, "FULL"),
)


class JaxConvLayer:
    """so3jax's side of a `ConvLayer`: its forward and its backward, each jitted alone.

    The backward is the layer's VJP (``jax.vjp`` under ``jit``: XLA drops the forward, whose
    output it does not use) for the kernel, the bias and, with ``input_grad``, the input.
    """

    def __init__(self, layer: ConvLayer, images: int, impl: str, seed: int):
        rng = np.random.default_rng(seed)
        op = functools.partial(
            layers.upsample_conv2d if layer.upsample else layers.conv2d, padding=layer.padding, impl=impl
        )
        self.x = jnp.asarray(rng.normal(size=(images, layer.side, layer.side, layer.cin)), jnp.float32)
        self.kernel = jnp.asarray(rng.normal(size=(3, 3, layer.cin, layer.cout)), jnp.float32)
        self.bias = jnp.asarray(rng.normal(size=(layer.cout,)), jnp.float32)
        self.forward = jax.jit(op)
        y = self.forward(self.x, self.kernel, self.bias)
        self.dy = jnp.asarray(rng.normal(size=y.shape), jnp.float32)
        if layer.input_grad:
            self.backward = jax.jit(lambda x, k, b, dy: jax.vjp(op, x, k, b)[1](dy))
        else:
            self.backward = jax.jit(lambda x, k, b, dy: jax.vjp(lambda k, b: op(x, k, b), k, b)[1](dy))
        self.time(1)

    def time(self, repeats: int) -> dict:
        """``{"forward": [...], "backward": [...]}``: wall seconds, ``repeats`` calls each."""
        seconds = {"forward": [], "backward": []}
        calls = {
            "forward": lambda: self.forward(self.x, self.kernel, self.bias),
            "backward": lambda: self.backward(self.x, self.kernel, self.bias, self.dy),
        }
        for part, call in calls.items():
            for _ in range(repeats):
                start = time.perf_counter()
                jax.block_until_ready(call())
                seconds[part].append(time.perf_counter() - start)
        return seconds
