"""The model as pure functions: images -> SO(3) -> Lie-Poisson rollout -> images.

For a window of ``tau`` frames ``I_0 .. I_{tau-1}``:

1. every frame is encoded, ``R_enc_t = gram_schmidt(E(I_t))``; with an encoder context
   of ``k > 1`` frames (``ModelSpec.encoder_context``) the encoder sees frame ``t`` and
   the ``k - 1`` frames before it stacked on the channels, ``E(I_{t-k+1}, .., I_t)``, so
   a window carries ``k - 1`` leading context frames that are encoded into no rotation
   of their own (``windows`` are then ``(B, k - 1 + tau, H, W, 3)``);
2. the initial state comes from the first two encodings: ``q_0 = quat(R_enc_0)``,
   ``Omega_0 = log(R_enc_0^T R_enc_1) / dt`` and ``pi_0 = J Omega_0`` (the paper's); or,
   with ``ModelSpec.initial_state_frames = k > 2``, from the least-squares line through
   the first ``k`` encodings in the tangent space, taken at their centre and rolled back
   to frame 0 with ``J`` (`initial_state_from_encodings`);
3. ``(q, pi)`` is rolled out ``tau - 1`` frames with the learned ``J^-1``;
4. each predicted rotation ``R_hat_t`` (``t >= 1``) is decoded from its own
   ``s2s2_from_rotation`` alone, and every encoding is decoded for the autoencoder term.

The learned parameters are ``{"encoder", "decoder", "inertia"}``; ``inertia`` holds the
6 numbers of ``J = spd_from_params(.)`` (the physical tensor, so its eigenvalues can be
read as principal moments; ``J^-1`` is its inverse).

The same backbone carries the paper's baselines (``ModelSpec.dynamics``, `so3jax.baselines`):
``"lstm"`` predicts each frame's latent from the encodings of the frames before it
(teacher-forced in training), ``"neural_ode"`` rolls a learned ODE out from ``z_0``; their
parameters sit under ``"lstm"`` or ``"neural_ode"`` in place of ``"inertia"``.

``ModelSpec.unpool_with_ground_truth_indices`` is the paper's leaky decoder, an explicit
opt-in that exists only to measure the leak: every frame, predicted ones included, is
decoded by max-unpooling with the pooling indices of the encoder applied to the
ground-truth frame of the same step (BUILD_NOTES.md, "The paper's errata").
"""

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from so3jax import baselines, dynamics, inertia, so3
from so3jax.losses import (
    LossWeights,
    dynamics_loss,
    energy_loss,
    latent_momentum_loss,
    latent_rotation_loss,
    latent_vector_loss,
    reconstruction_loss,
)
from so3jax.networks import PAPER_DECODER_HIDDEN, Decoder, DecoderKind, Encoder

Variables = dict[str, Any]
Windows = Float[Array, "batch tau height width 3"]

# The parameter subtree that holds each dynamics model (the optimiser's "dynamics" group).
DYNAMICS_PARAMS = {"lie_poisson": "inertia", "lstm": "lstm", "neural_ode": "neural_ode"}


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Everything the forward pass needs to know that is not a learned parameter.

    Attributes:
      image_size: side of the square frames.
      decoder_kind: ``"mirror"`` (the paper's shapes) or ``"ray"`` (a per-pixel MLP on
        body-frame rays, `so3jax.networks`).
      frame_dt: time between frames in the model's time unit (``1e-3`` in seconds as the
        paper, or ``1.0`` when time is measured in frames).
      solver: ``so3jax.dynamics.rollout`` solver.
      rk4_substeps: RK4 steps a frame (`so3jax.dynamics.rollout`'s ``substeps``).
      initial_inertia: ``J`` at initialisation (isotropic by default).
      conv_impl: `so3jax.layers` convolution implementation (same mathematics).
      pool_impl: `so3jax.layers` max-pool implementation (same mathematics).
      conv_chunk_size: images per chunk of the convolution blocks (0: no chunking).
      dynamics: ``"lie_poisson"`` (the model), or the baselines ``"lstm"`` and ``"neural_ode"``.
      unpool_with_ground_truth_indices: the paper's leaky decoder (module docstring);
        never a default, needs ``decoder_kind="mirror"``.
      ray_decoder_width: hidden units a layer of the ray decoder.
      ray_decoder_depth: hidden layers of the ray decoder.
      ray_decoder_octaves: Fourier-feature octaves of the ray decoder's inputs (0: none).
      decoder_input_octaves: Fourier-feature octaves of the mirror decoder's six inputs
        (`so3jax.networks.Decoder`'s ``input_octaves``; 0: none, the paper's decoder). The
        decoder still sees the rotation and nothing else.
      decoder_hidden: the mirror decoder's two hidden layers before its spatial map
        (`so3jax.networks.Decoder`'s ``hidden``; the paper's 84 and 120).
      encoder_context: frames the encoder sees for one rotation: frame ``t`` and the
        ``encoder_context - 1`` frames before it, stacked on the channels (1: the paper's
        one-frame encoder). One frame cannot tell apart the poses a face's symmetry maps
        onto each other when the camera sees the box face-on; the frames before it can.
      initial_state_frames: encodings the Lie-Poisson initial state is fitted to
        (`initial_state_from_encodings`; 2: the paper's ``pi_0 = J log(R_0^T R_1) / dt``).
        Each encoding is a few hundredths of a radian off, as much as the body turns in
        a frame, so two frames give a noisy rate; more average the noise out.
      initial_state_fit_steps: Levenberg-Marquardt iterations that refine that state
        against the pixels of the conditioning frames, through this decoder
        (`so3jax.state_fit`; 0: the encodings' state, the paper's). Evaluation's rollouts
        use it (`so3jax.evaluate`); training's windows keep the encodings' state.
      initial_state_symmetry_check: before that state is taken from the encodings, the
        odd one off by a symmetry of ``J`` (a half-turn about a principal axis) is turned
        back to agree with the majority (`so3jax.state_fit.agree_by_symmetries`;
        evaluation only, off: the paper's).
      initial_state_consensus_angle: then the encodings further than this many radians
        from the window's consensus line are replaced by the line through the others
        (`so3jax.state_fit.replace_by_consensus`; evaluation only, 0: off, the paper's).
      initial_state_consensus_starts: angles in radians, each adding a start to the fit:
        the window with its encodings further than that angle from its consensus line
        replaced. Every start is fitted to the conditioning pixels and the fit with the
        lowest pixel cost is kept (ties keep the window's own start); needs
        ``initial_state_fit_steps`` (evaluation only, empty: one start, the paper's).
      initial_state_pair_starts: this many more starts, from the lines of constant rate
        through a pair of the window's encodings (`so3jax.state_fit.pair_lines`): of all
        the window's pairs, those whose unfitted rollout draws the conditioning frames
        best. A window with most of its encodings grossly off has no consensus, but two
        right ones still draw the frames; needs ``initial_state_fit_steps`` (evaluation
        only, 0: none, the paper's).
      initial_state_fit_rolls: 1, 2 or 4. Above 1, the start the fit kept is fitted again,
        ``initial_state_fit_steps`` more iterations, to the conditioning frames and their
        rolls by ``k < rolls`` quarter turns, each against the decoder at ``R_z(k pi/2) R``
        (the camera's exact roll symmetry, `so3jax.state_fit`): the decoder's
        pose-dependent errors average instead of steering the state. It needs a latent
        whose world frame is the camera's (the pose-first stage's; a config refuses it
        without that stage); evaluation only, 1: the frames alone, the paper's.
    """

    image_size: int = 28
    decoder_kind: DecoderKind = "mirror"
    frame_dt: float = 1e-3
    solver: str = "rk4"
    rk4_substeps: int = 1
    initial_inertia: tuple[float, float, float] = (1.0, 1.0, 1.0)
    conv_impl: str = "xla"
    pool_impl: str = "xla"
    conv_chunk_size: int = 0
    dynamics: str = "lie_poisson"
    unpool_with_ground_truth_indices: bool = False
    ray_decoder_width: int = 64
    ray_decoder_depth: int = 3
    ray_decoder_octaves: int = 0
    decoder_input_octaves: int = 0
    decoder_hidden: tuple[int, int] = PAPER_DECODER_HIDDEN
    encoder_context: int = 1
    initial_state_frames: int = 2
    initial_state_fit_steps: int = 0
    initial_state_symmetry_check: bool = False
    initial_state_consensus_angle: float = 0.0
    initial_state_consensus_starts: tuple[float, ...] = ()
    initial_state_pair_starts: int = 0
    initial_state_fit_rolls: int = 1

    def __post_init__(self):
        check_spec_fields(lambda field: getattr(self, field))

    @property
    def context_frames(self) -> int:
        """Leading frames of a sequence that only give context: ``encoder_context - 1``."""
        return self.encoder_context - 1


# Every `ModelSpec` field's default: the paper's model.
SPEC_DEFAULTS = {field.name: field.default for field in dataclasses.fields(ModelSpec)}


def check_spec_fields(value: Callable[[str], Any], name: Callable[[str], str] = str) -> None:
    """The rules `ModelSpec`'s fields obey, alone and together: one place for both callers.

    `ModelSpec` checks itself with them; `so3jax.train.validate_config` checks a config's
    ``model`` section before any work starts, with each field named as the config spells it.

    Args:
      value: the value of a `ModelSpec` field, by its name.
      name: how a message names a field (``"config.model." + field`` for a config).

    Raises:
      ValueError: naming the first bad field, its value and what it should be.
    """
    kind, dyn, leak = value("decoder_kind"), value("dynamics"), value("unpool_with_ground_truth_indices")
    octaves, hidden = value("decoder_input_octaves"), value("decoder_hidden")
    fit_steps, state_frames, context = (
        value("initial_state_fit_steps"), value("initial_state_frames"), value("encoder_context")
    )  # fmt: skip
    symmetry_check = value("initial_state_symmetry_check")
    consensus = value("initial_state_consensus_angle")
    consensus_starts = value("initial_state_consensus_starts")
    pair_starts = value("initial_state_pair_starts")
    fit_rolls = value("initial_state_fit_rolls")
    if dyn not in DYNAMICS_PARAMS:
        raise ValueError(f"{name('dynamics')} must be one of {sorted(DYNAMICS_PARAMS)}, got {dyn!r}")
    if not (isinstance(octaves, int) and octaves >= 0):
        raise ValueError(f"{name('decoder_input_octaves')} must be a non-negative integer, got {octaves!r}")
    if not (
        isinstance(hidden, (tuple, list)) and len(hidden) == 2 and all(isinstance(n, int) and n > 0 for n in hidden)
    ):
        raise ValueError(f"{name('decoder_hidden')} must be two positive integers, got {hidden!r}")
    if not (isinstance(fit_steps, int) and fit_steps >= 0):
        raise ValueError(f"{name('initial_state_fit_steps')} must be a non-negative integer, got {fit_steps!r}")
    if not (isinstance(state_frames, int) and state_frames >= 2):
        raise ValueError(f"{name('initial_state_frames')} must be an integer of at least 2, got {state_frames!r}")
    if not isinstance(symmetry_check, bool):
        raise ValueError(f"{name('initial_state_symmetry_check')} must be True or False, got {symmetry_check!r}")
    if not (isinstance(consensus, (int, float)) and not isinstance(consensus, bool) and 0 <= consensus < math.pi):
        raise ValueError(
            f"{name('initial_state_consensus_angle')} must be an angle in [0, pi) radians (0: off), got {consensus!r}"
        )
    if not (
        isinstance(consensus_starts, (tuple, list))
        and all(isinstance(a, (int, float)) and not isinstance(a, bool) and 0 < a < math.pi for a in consensus_starts)
    ):
        raise ValueError(
            f"{name('initial_state_consensus_starts')} must be angles in (0, pi) radians (empty: off), "
            f"got {consensus_starts!r}"
        )
    if consensus_starts and not fit_steps:
        raise ValueError(
            f"{name('initial_state_consensus_starts')}={tuple(consensus_starts)} needs "
            f"{name('initial_state_fit_steps')} > 0: each start's fit to the conditioning pixels chooses among them"
        )
    if not (isinstance(pair_starts, int) and not isinstance(pair_starts, bool) and pair_starts >= 0):
        raise ValueError(f"{name('initial_state_pair_starts')} must be a non-negative integer, got {pair_starts!r}")
    if pair_starts and state_frames < 3:
        raise ValueError(
            f"{name('initial_state_pair_starts')}={pair_starts} needs {name('initial_state_frames')} >= 3, got "
            f"{state_frames}: a two-frame window's one pair is the window itself"
        )
    if pair_starts > state_frames * (state_frames - 1) // 2:
        raise ValueError(
            f"{name('initial_state_pair_starts')}={pair_starts} exceeds the {state_frames * (state_frames - 1) // 2} "
            f"pairs of a window of {name('initial_state_frames')}={state_frames} encodings"
        )
    if pair_starts and not fit_steps:
        raise ValueError(
            f"{name('initial_state_pair_starts')}={pair_starts} needs {name('initial_state_fit_steps')} > 0: each "
            f"start's fit to the conditioning pixels chooses among them"
        )
    if not (isinstance(fit_rolls, int) and not isinstance(fit_rolls, bool) and fit_rolls in (1, 2, 4)):
        raise ValueError(f"{name('initial_state_fit_rolls')} must be 1, 2 or 4 (quarter turns), got {fit_rolls!r}")
    if fit_rolls > 1 and not fit_steps:
        raise ValueError(
            f"{name('initial_state_fit_rolls')}={fit_rolls} needs {name('initial_state_fit_steps')} > 0: the rolls "
            f"are more pixels for the fit"
        )
    if not (isinstance(context, int) and context >= 1):
        raise ValueError(f"{name('encoder_context')} must be a positive integer (frames), got {context!r}")
    # Fields that only the mirror decoder, or only the rigid-body state, uses: set away from
    # their defaults, they need it.
    for field, shown, ray_fields in (
        ("decoder_input_octaves", octaves, ("ray_decoder_octaves",)),
        ("decoder_hidden", tuple(hidden), ("ray_decoder_width", "ray_decoder_depth")),
    ):
        if shown != SPEC_DEFAULTS[field] and kind != "mirror":
            raise ValueError(
                f"{name(field)}={shown} is a field of the 'mirror' decoder, got {name('decoder_kind')}={kind!r} "
                f"(the ray decoder has {' and '.join(map(name, ray_fields))})"
            )
    for field, shown in (
        ("initial_state_fit_steps", fit_steps),
        ("initial_state_frames", state_frames),
        ("initial_state_symmetry_check", symmetry_check),
        ("initial_state_consensus_angle", consensus),
        ("initial_state_consensus_starts", tuple(consensus_starts)),
        ("initial_state_pair_starts", pair_starts),
        ("initial_state_fit_rolls", fit_rolls),
    ):
        if shown != SPEC_DEFAULTS[field] and dyn != "lie_poisson":
            raise ValueError(
                f"{name(field)}={shown} needs {name('dynamics')}='lie_poisson' (the baselines have no rigid-body "
                f"state), got {dyn!r}"
            )
    if fit_steps and leak:
        raise ValueError(
            f"{name('initial_state_fit_steps')} needs a decoder that draws a frame from a rotation alone; the leaky "
            f"decoder ({name('unpool_with_ground_truth_indices')}) does not"
        )
    if leak and context != 1:
        raise ValueError(
            f"{name('unpool_with_ground_truth_indices')} needs {name('encoder_context')}=1 (it unpools one "
            f"frame's pools), got {context}"
        )
    if leak and kind != "mirror":
        raise ValueError(
            f"{name('unpool_with_ground_truth_indices')} needs {name('decoder_kind')}='mirror' (it unpools the "
            f"encoder's pools), got {kind!r}"
        )


class WindowPrediction(NamedTuple):
    """What one forward pass over a batch of windows produces.

    The momentum and inertia fields belong to the Lie-Poisson model and are None for the
    baselines; ``predicted_latents`` belongs to the baselines and is None for the model.

    Attributes:
      encoded_rotations: ``(B, tau, 3, 3)`` ``R_enc_t``.
      reconstructions: ``(B, tau, H, W, 3)`` ``D(E(I_t))``.
      predicted_rotations: ``(B, tau, 3, 3)`` predicted rotations (``t = 0`` is the initial
        state's: ``R_enc_0`` with the paper's two-frame state).
      predictions: ``(B, tau - 1, H, W, 3)`` frames ``t = 1 ..`` decoded from predictions.
      predicted_momenta: ``(B, tau, 3)`` rollout ``pi_t``.
      inverse_inertia: ``(3, 3)`` learned ``J^-1``.
      predicted_latents: ``(B, tau - 1, 6)`` a baseline's free latents for ``t = 1 ..``.
      encoded_rates: ``(B, tau - 1, 3)`` ``Omega(R_enc_t, R_enc_{t+1})``.
      inertia_tensor: ``(3, 3)`` learned ``J``.
    """

    encoded_rotations: jax.Array
    reconstructions: jax.Array
    predicted_rotations: jax.Array
    predictions: jax.Array
    predicted_momenta: jax.Array | None = None
    inverse_inertia: jax.Array | None = None
    predicted_latents: jax.Array | None = None
    encoded_rates: jax.Array | None = None
    inertia_tensor: jax.Array | None = None

    @property
    def encoded_momenta(self) -> jax.Array | None:
        """``(B, tau - 1, 3)`` ``J Omega(R_enc_t, R_enc_{t+1})`` (None for the baselines)."""
        return None if self.encoded_rates is None else self.encoded_rates @ self.inertia_tensor.T


def networks(spec: ModelSpec) -> tuple[Encoder, Decoder]:
    """The encoder and decoder modules of a model spec."""
    encoder = Encoder(conv_impl=spec.conv_impl, pool_impl=spec.pool_impl, chunk_size=spec.conv_chunk_size)
    decoder = Decoder(
        image_size=spec.image_size, kind=spec.decoder_kind, conv_impl=spec.conv_impl, chunk_size=spec.conv_chunk_size,
        ray_width=spec.ray_decoder_width, ray_depth=spec.ray_decoder_depth, ray_octaves=spec.ray_decoder_octaves,
        input_octaves=spec.decoder_input_octaves, hidden=tuple(spec.decoder_hidden),
    )  # fmt: skip
    return encoder, decoder


def init_variables(spec: ModelSpec, *, key: jax.Array) -> Variables:
    """Initial ``{"params": ..., "batch_stats": ...}`` of a model.

    Args:
      spec: the model's shapes and constants.
      key: PRNG key for the network initialisers.

    Returns:
      Flax variables; ``params["inertia"]`` encodes ``diag(spec.initial_inertia)`` (the
      baselines have ``params["lstm"]`` or ``params["neural_ode"]`` instead).
    """
    encoder, decoder = networks(spec)
    encoder_key, decoder_key, dynamics_key = jax.random.split(key, 3)
    image = jnp.zeros((2, spec.image_size, spec.image_size, 3 * spec.encoder_context), jnp.float32)
    encoder_variables = encoder.init(encoder_key, image, train=False)
    decoder_variables = decoder.init(decoder_key, jnp.zeros((2, 6), jnp.float32), train=False)
    if spec.dynamics == "lie_poisson":
        dynamics_params = inertia.params_from_spd(jnp.diag(jnp.asarray(spec.initial_inertia, jnp.float32)))
    elif spec.dynamics == "lstm":
        dynamics_params = baselines.init_lstm(key=dynamics_key)
    else:
        dynamics_params = baselines.init_neural_ode(key=dynamics_key)
    return {
        "params": {
            "encoder": encoder_variables["params"],
            "decoder": decoder_variables["params"],
            DYNAMICS_PARAMS[spec.dynamics]: dynamics_params,
        },
        # The ray decoder has no batch norm: an empty collection keeps the tree's shape.
        "batch_stats": {
            "encoder": encoder_variables["batch_stats"],
            "decoder": decoder_variables.get("batch_stats", {}),
        },
    }


def _apply(module, params, batch_stats, inputs, train: bool, **kwargs):
    variables = {"params": params, "batch_stats": batch_stats}
    if train:
        outputs, updates = module.apply(variables, inputs, train=True, mutable=["batch_stats"], **kwargs)
        return outputs, updates.get("batch_stats", {})
    return module.apply(variables, inputs, train=False, **kwargs), batch_stats


def encode(
    spec: ModelSpec,
    variables: Variables,
    images: Float[Array, "n h w 3"],
    *,
    train: bool = False,
    return_pool_masks: bool = False,
):
    """Images -> rotations ``gram_schmidt(E(I))``.

    Args:
      spec: the model spec.
      variables: Flax variables from `init_variables`.
      images: ``(n, H, W, 3 * spec.encoder_context)`` floats in [0, 1]: frames, or
        `context_stacks` of them.
      train: batch statistics mode.
      return_pool_masks: also return the encoder's max-pool argmax masks (for the leaky
        decoder).

    Returns:
      ``((n, 3, 3) rotations, updated encoder batch_stats)``, or with
      ``return_pool_masks`` ``(((n, 3, 3) rotations, masks), batch_stats)``.
    """
    encoder, _ = networks(spec)
    outputs, stats = _apply(
        encoder, variables["params"]["encoder"], variables["batch_stats"]["encoder"], images, train,
        return_pool_masks=return_pool_masks,
    )  # fmt: skip
    latents, masks = outputs if return_pool_masks else (outputs, None)
    rotations = so3.gram_schmidt(latents[..., :3], latents[..., 3:])
    return ((rotations, masks), stats) if return_pool_masks else (rotations, stats)


def context_stacks(frames: Float[Array, "... t h w c"], context: int) -> Float[Array, "... s h w kc"]:
    """Each frame with the ``context - 1`` frames before it, stacked on the channels.

    Args:
      frames: ``(..., T, H, W, C)`` consecutive frames.
      context: frames a stack holds (``ModelSpec.encoder_context``), at most ``T``.

    Returns:
      ``(..., T - context + 1, H, W, context * C)``: stack ``s`` is frames
      ``s .. s + context - 1``, oldest first, so it belongs to frame ``s + context - 1``.
    """
    count = frames.shape[-4] - context + 1
    if count < 1:
        raise ValueError(f"{frames.shape[-4]} frames are fewer than an encoder context of {context}")
    if context == 1:
        return frames
    return jnp.concatenate([frames[..., offset : offset + count, :, :, :] for offset in range(context)], axis=-1)


def encode_sequence(spec: ModelSpec, variables: Variables, frames: Float[Array, "... t h w 3"], *, train: bool = False):
    """The rotations of consecutive frames: every frame that has its encoder context.

    Args:
      spec: the model spec (its ``encoder_context``).
      variables: Flax variables.
      frames: ``(..., T, H, W, 3)`` consecutive frames in [0, 1].
      train: batch statistics mode.

    Returns:
      ``((..., T - spec.context_frames, 3, 3) rotations of frames ``spec.context_frames ..
      T - 1``, updated encoder batch_stats)``.
    """
    stacks = context_stacks(frames, spec.encoder_context)
    rotations, stats = encode(spec, variables, stacks.reshape(-1, *stacks.shape[-3:]), train=train)
    return rotations.reshape(*stacks.shape[:-3], 3, 3), stats


def encode_for_decoding(spec: ModelSpec, variables: Variables, images, *, train: bool = False):
    """`encode`, plus the pool masks the decoder needs: only the leaky decoder's, else None.

    Returns:
      ``((n, 3, 3) rotations, masks or None, updated encoder batch_stats)``.
    """
    if spec.unpool_with_ground_truth_indices:
        (rotations, masks), stats = encode(spec, variables, images, train=train, return_pool_masks=True)
        return rotations, masks, stats
    rotations, stats = encode(spec, variables, images, train=train)
    return rotations, None, stats


def encode_sequence_for_decoding(spec: ModelSpec, variables: Variables, frames, *, train: bool = False):
    """`encode_sequence` of ``(T, H, W, 3)`` frames, plus the leaky decoder's pool masks (else None).

    Returns:
      ``((T - spec.context_frames, 3, 3) rotations of frames ``spec.context_frames ..``,
      masks or None, updated encoder batch_stats)``.
    """
    if spec.context_frames:
        rotations, stats = encode_sequence(spec, variables, frames, train=train)
        return rotations, None, stats
    return encode_for_decoding(spec, variables, frames, train=train)


def decode(
    spec: ModelSpec,
    variables: Variables,
    rotations: Float[Array, "n 3 3"],
    *,
    train: bool = False,
    pool_masks=None,
):
    """Rotations -> images, through the 6 numbers of `so3.s2s2_from_rotation` alone.

    Args:
      spec: the model spec.
      variables: Flax variables.
      rotations: ``(n, 3, 3)``.
      train: batch statistics mode.
      pool_masks: None, or (leaky decoder only) the encoder's pool masks of the
        ground-truth frames to unpool the ``n`` frames with.

    Returns:
      ``((n, H, W, 3) images, updated decoder batch_stats)``.
    """
    _, decoder = networks(spec)
    latents = baselines.latent_from_rotation(rotations)
    return _apply(
        decoder, variables["params"]["decoder"], variables["batch_stats"]["decoder"], latents, train,
        pool_masks=pool_masks,
    )  # fmt: skip


def inverse_inertia_of(params: Variables) -> Float[Array, "3 3"]:
    """The learned ``J^-1`` of a parameter tree."""
    return jnp.linalg.inv(inertia.spd_from_params(params["inertia"]))


def initial_state(rotation_0, rotation_1, inertia_tensor, frame_dt: float) -> dynamics.RigidBodyState:
    """``(q_0, pi_0)`` from two consecutive rotations: ``pi_0 = J log(R0^T R1) / dt``.

    Args:
      rotation_0: ``(..., 3, 3)`` first rotation.
      rotation_1: ``(..., 3, 3)`` the next frame's rotation.
      inertia_tensor: ``(3, 3)`` ``J``.
      frame_dt: time between the frames.

    Returns:
      The state at the first frame.
    """
    omega = so3.angular_velocity(rotation_0, rotation_1, frame_dt)
    return dynamics.RigidBodyState(q=so3.rotation_to_quaternion(rotation_0), pi=omega @ inertia_tensor.T)


def slope_weights(count: int) -> np.ndarray:
    """``(count,)`` weights ``w`` of the least-squares slope ``b = sum_j w_j x_j`` of a line ``x_j ~ a + j b``."""
    centred = np.arange(count, dtype=np.float64) - (count - 1) / 2
    return centred / np.sum(centred**2)


def initial_state_from_encodings(
    rotations, inertia_tensor, frame_dt: float, *, solver: str = "rk4", substeps: int = 1, frames_before: int = 0
) -> dynamics.RigidBodyState:
    """``(q_0, pi_0)`` at the first of ``k`` consecutive rotations, from all ``k``.

    ``k = 2`` is the paper's `initial_state`. For ``k > 2`` the rotations are written in
    the tangent space of the first, ``x_j = log(R_0^T R_j)``, and a line ``x_j = a + j b``
    is fitted by least squares. The line passes through the mean of the ``x_j`` at the
    window's centre ``c = (k - 1) / 2``, where its slope is the body rate to second order
    (attached to the first frame, a noise-free Euler top's rate is off by ``~c`` frames
    of its change: 11 % at ``k = 5`` and the datasets' speeds, against 0.6 % at the
    centre). So the state is taken at the centre, ``R_c = R_0 exp(mean_j x_j)`` with
    ``pi_c = J b / dt``, and rolled back to the first frame with ``J`` (the Lie-Poisson
    equations are reversible: ``(q, pi)`` back by ``t`` is ``(q, -pi)`` forward by ``t``,
    with the momentum negated again). On a path of constant body rate, ``R_j = R_0 exp(j
    dt hat(Omega))``, a solution for an isotropic ``J`` or a spin about a principal axis,
    this is the path itself. With independent errors of variance ``s^2`` on each rotation,
    the rate's variance is ``12 s^2 / (k (k^2 - 1) dt^2)`` against the paper's ``2 s^2 /
    dt^2`` (a twentieth at ``k = 5``), and the centre's ``s^2 / k``.

    Args:
      rotations: ``(..., k, 3, 3)`` consecutive rotations, ``k >= 2``.
      inertia_tensor: ``(3, 3)`` ``J``.
      frame_dt: time between the frames.
      solver: `so3jax.dynamics.rollout` solver of the roll back.
      substeps: RK4 steps a frame of the roll back.
      frames_before: the state is returned this many frames before the first rotation,
        rolled back in one pass (`so3jax.evaluate` starts its fit to the conditioning
        pixels there).

    Returns:
      The state at the first of the rotations, or ``frames_before`` frames before it.
    """
    count = rotations.shape[-3]
    leading = rotations.shape[:-3]
    rotations = rotations.reshape(-1, count, 3, 3)
    if count == 2:
        start = initial_state(rotations[:, 0], rotations[:, 1], inertia_tensor, frame_dt)
        q, pi, span = start.q, start.pi, frames_before
    else:
        first = rotations[:, 0]
        tangent = so3.log(jnp.swapaxes(first, -1, -2)[:, None] @ rotations)  # (n, k, 3); x_0 = 0
        weights = jnp.asarray(slope_weights(count), rotations.dtype)
        rate = jnp.einsum("j,njc->nc", weights, tangent) / frame_dt
        centre = first @ so3.exp(tangent.mean(axis=1))
        q, pi = so3.rotation_to_quaternion(centre), rate @ inertia_tensor.T
        span = (count - 1) / 2 + frames_before  # frames from the centre back to the state
    if span:
        back = jax.vmap(
            lambda q, pi: dynamics.rollout(
                q, -pi, jnp.linalg.inv(inertia_tensor), span * frame_dt, 1,
                solver=solver, substeps=math.ceil(substeps * span) if solver == "rk4" else 1,
            )
        )(q, pi)  # fmt: skip
        q, pi = back.q[:, -1], -back.pi[:, -1]
    return dynamics.RigidBodyState(q=q.reshape(*leading, 4), pi=pi.reshape(*leading, 3))


def predict_windows(spec: ModelSpec, variables: Variables, windows: Windows, *, train: bool):
    """The full forward pass over a batch of windows (steps 1-4 of the module docstring).

    Args:
      spec: the model spec.
      variables: Flax variables.
      windows: ``(B, spec.context_frames + tau, H, W, 3)`` float frames in [0, 1],
        ``tau >= spec.initial_state_frames + 1``: the leading context frames, then the
        ``tau`` frames predicted.
      train: batch statistics mode.

    Returns:
      ``(WindowPrediction, new batch_stats)``; its frames are the last ``tau`` of the
      windows (`predicted_frames`).
    """
    batch, tau = windows.shape[0], windows.shape[1] - spec.context_frames
    needed = spec.initial_state_frames + 1
    if tau < needed:
        raise ValueError(
            f"windows need at least {spec.context_frames + needed} frames ({spec.context_frames} of encoder context, "
            f"{spec.initial_state_frames} to condition, 1 to predict), got {windows.shape[1]}"
        )
    params = variables["params"]
    frames = context_stacks(windows, spec.encoder_context).reshape(batch * tau, *windows.shape[2:4], -1)
    encoded, masks, encoder_stats = encode_for_decoding(spec, variables, frames, train=train)
    encoded = encoded.reshape(batch, tau, 3, 3)
    windows = predicted_frames(spec, windows)
    fields = {}
    if spec.dynamics == "lie_poisson":
        inertia_tensor = inertia.spd_from_params(params["inertia"])
        inverse_inertia = jnp.linalg.inv(inertia_tensor)
        omegas = so3.angular_velocity(encoded[:, :-1], encoded[:, 1:], spec.frame_dt)
        start = initial_state_from_encodings(
            encoded[:, : spec.initial_state_frames], inertia_tensor, spec.frame_dt,
            solver=spec.solver, substeps=spec.rk4_substeps,
        )  # fmt: skip
        rollout = jax.vmap(
            lambda q, pi: dynamics.rollout(
                q, pi, inverse_inertia, spec.frame_dt, tau - 1, solver=spec.solver, substeps=spec.rk4_substeps
            )
        )
        states = rollout(start.q, start.pi)
        predicted = so3.quaternion_to_rotation(states.q)
        fields = dict(
            predicted_momenta=states.pi, inverse_inertia=inverse_inertia, encoded_rates=omegas,
            inertia_tensor=inertia_tensor,
        )  # fmt: skip
    else:
        latents = baselines.latent_from_rotation(encoded)
        if spec.dynamics == "lstm":
            free = jax.vmap(lambda z: baselines.lstm_teacher_forced(params["lstm"], z[:-1]))(latents)
        else:
            free = jax.vmap(lambda z: baselines.neural_ode_rollout(params["neural_ode"], z[0], tau - 1)[1:])(latents)
        predicted = jnp.concatenate([encoded[:, :1], baselines.rotation_from_latent(free)], axis=1)
        fields = dict(predicted_latents=free)
    encoded_flat, predicted_flat = encoded.reshape(-1, 3, 3), predicted[:, 1:].reshape(-1, 3, 3)
    # One decoder call for reconstructions and predictions: one set of batch statistics.
    decode_masks = None
    if masks is not None:
        # The leak: predicted frame t is unpooled with the indices of ground-truth frame t.
        def with_predicted_steps(mask):
            steps = mask.reshape(batch, tau, *mask.shape[1:])[:, 1:].reshape(-1, *mask.shape[1:])
            return jnp.concatenate([mask, steps], axis=0)

        decode_masks = jax.tree.map(with_predicted_steps, masks)
    to_decode = jnp.concatenate([encoded_flat, predicted_flat], axis=0)
    decoded, decoder_stats = decode(spec, variables, to_decode, train=train, pool_masks=decode_masks)
    reconstructions, predictions = decoded[: batch * tau], decoded[batch * tau :]
    prediction = WindowPrediction(
        encoded_rotations=encoded,
        reconstructions=reconstructions.reshape(windows.shape),
        predicted_rotations=predicted,
        predictions=predictions.reshape(batch, tau - 1, *windows.shape[2:]),
        **fields,
    )
    return prediction, {"encoder": encoder_stats, "decoder": decoder_stats}


def predicted_frames(spec: ModelSpec, windows: Windows) -> Windows:
    """The frames of windows that a forward pass encodes and predicts: all but the context.

    Args:
      spec: the model spec.
      windows: ``(B, spec.context_frames + tau, H, W, 3)``.

    Returns:
      ``(B, tau, H, W, 3)``.
    """
    return windows[:, spec.context_frames :]


def loss_terms(windows: Windows, prediction: WindowPrediction) -> dict[str, jax.Array]:
    """Every loss term of a forward pass, unweighted.

    Args:
      windows: the ``(B, tau, H, W, 3)`` frames the prediction covers (`predicted_frames`
        of the windows it was made from).
      prediction: the forward pass.

    Returns:
      ``{"ae", "dyn", "latent_rotation", "latent_momentum", "energy", "latent_vector"}``
      scalars. The model's latent terms are the first three latent ones; a baseline's
      latent term is ``latent_vector`` (the paper's MSE between encoded and predicted
      6-d latents). Terms that do not apply to a model are exactly 0.
    """
    zero = jnp.zeros((), windows.dtype)
    terms = {
        "ae": reconstruction_loss(windows, prediction.reconstructions),
        "dyn": dynamics_loss(windows[:, 1:], prediction.predictions),
        "latent_rotation": zero,
        "latent_momentum": zero,
        "energy": zero,
        "latent_vector": zero,
    }
    encoded_rotations = prediction.encoded_rotations
    if prediction.predicted_latents is not None:
        encoded_latents = baselines.latent_from_rotation(encoded_rotations[:, 1:])
        terms["latent_vector"] = latent_vector_loss(encoded_latents, prediction.predicted_latents)
        return terms
    terms["latent_rotation"] = latent_rotation_loss(encoded_rotations[:, 1:], prediction.predicted_rotations[:, 1:])
    encoded_momenta = prediction.encoded_momenta
    # Encoded momenta exist for t = 0 .. tau-2; t = 0 is the rollout's own start.
    terms["latent_momentum"] = latent_momentum_loss(encoded_momenta[:, 1:], prediction.predicted_momenta[:, 1:-1])
    terms["energy"] = energy_loss(encoded_momenta, prediction.inverse_inertia)
    return terms


def total_loss(terms: dict[str, jax.Array], weights: LossWeights) -> jax.Array:
    """Weighted sum of the loss terms."""
    return sum(getattr(weights, name) * value for name, value in terms.items())
