"""The paper's two baseline dynamics models (appendix "Baselines"), on the 6-d latent.

Both baselines share the model's encoder and decoder. Their latent is the 6-vector
``z = (u, v)`` of `so3jax.so3.s2s2_from_rotation` of the encoded rotation (the two unit
columns the decoder reads); a predicted ``z`` is decoded through
``gram_schmidt(z[:3], z[3:])``, so every method decodes a rotation and the decoder sees
the same kind of input whatever the dynamics.

- LSTM (`LSTMDynamics`): three stacked LSTM layers of 50 units reading ``z_t`` (6 in),
  and a learned linear map from the top layer's output to ``z_{t+1}`` (6 out). Trained
  teacher-forced, one step ahead from every prefix of the window (the paper: "predict a
  single step from 9 sequential latent vectors"); at evaluation it reads the
  conditioning latents and then feeds back its own predictions, projected back onto
  S2 x S2 so that its inputs stay of the kind it was trained on. The paper starts from a
  random hidden state; here it starts from zeros, so a prediction is a function of the
  inputs alone.
- Neural ODE (`NeuralODEField`): ``dz/ds = f(z)``, ``f`` an MLP 6 -> 50 -> 50 -> 6 with ELU,
  integrated by RK4 (diffrax, the `so3jax.dynamics.RK4` tableau) one step a frame, from
  the latent of one conditioning frame. ``s`` is time in frames: a different time unit
  only rescales ``f``'s last layer, and frames keep its initial outputs at the scale of
  one frame's motion.
"""

import diffrax
import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from so3jax import so3
from so3jax.dynamics import RK4

Latent = Float[Array, "6"]
Latents = Float[Array, "time 6"]

LSTM_LAYERS = 3
LSTM_HIDDEN = 50
NEURAL_ODE_HIDDEN = 50


def latent_from_rotation(rotation: Float[Array, "*b 3 3"]) -> Float[Array, "*b 6"]:
    """``z = (u, v)``: the first two columns of ``R``, the 6 numbers the decoder reads."""
    u, v = so3.s2s2_from_rotation(rotation)
    return jnp.concatenate([u, v], axis=-1)


def rotation_from_latent(latent: Float[Array, "*b 6"]) -> Float[Array, "*b 3 3"]:
    """The rotation of a free 6-vector: ``gram_schmidt(z[:3], z[3:])``."""
    return so3.gram_schmidt(latent[..., :3], latent[..., 3:])


def project_latent(latent: Float[Array, "*b 6"]) -> Float[Array, "*b 6"]:
    """A free 6-vector's nearest point of the decoder's input set (S2 x S2, orthogonal)."""
    return latent_from_rotation(rotation_from_latent(latent))


class LSTMDynamics(nn.Module):
    """One step of the LSTM baseline: ``(carry, z_t) -> (carry, z_hat_{t+1})``.

    The carry is a tuple of ``(c, h)`` pairs, one per layer (`initial_carry`).
    """

    @nn.compact
    def __call__(self, carry, latent: Latent):
        new_carry, x = [], latent
        for layer in range(LSTM_LAYERS):
            layer_carry, x = nn.OptimizedLSTMCell(LSTM_HIDDEN, name=f"lstm_{layer}")(carry[layer], x)
            new_carry.append(layer_carry)
        return tuple(new_carry), nn.Dense(6, name="readout")(x)

    @staticmethod
    def initial_carry(dtype=jnp.float32):
        """Zero cell and hidden states of every layer."""
        zeros = jnp.zeros((LSTM_HIDDEN,), dtype)
        return tuple((zeros, zeros) for _ in range(LSTM_LAYERS))


class NeuralODEField(nn.Module):
    """The Neural ODE baseline's vector field ``f(z)``: MLP 6 -> 50 -> 50 -> 6, ELU."""

    @nn.compact
    def __call__(self, latent: Latent) -> Latent:
        x = nn.elu(nn.Dense(NEURAL_ODE_HIDDEN)(latent))
        x = nn.elu(nn.Dense(NEURAL_ODE_HIDDEN)(x))
        return nn.Dense(6)(x)


def init_lstm(*, key: jax.Array):
    """Initial parameters of `LSTMDynamics`."""
    return LSTMDynamics().init(key, LSTMDynamics.initial_carry(), jnp.zeros((6,)))["params"]


def init_neural_ode(*, key: jax.Array):
    """Initial parameters of `NeuralODEField`."""
    return NeuralODEField().init(key, jnp.zeros((6,)))["params"]


def lstm_teacher_forced(params, latents: Latents) -> Latents:
    """One-step predictions from every prefix: output ``t`` predicts ``z_{t+1}`` from ``z_0..z_t``.

    Args:
      params: `LSTMDynamics` parameters.
      latents: ``(T, 6)`` encoded latents of one window.

    Returns:
      ``(T, 6)`` free (unprojected) predictions of ``z_1 .. z_T``.
    """

    def step(carry, latent):
        return LSTMDynamics().apply({"params": params}, carry, latent)

    _, predictions = jax.lax.scan(step, LSTMDynamics.initial_carry(latents.dtype), latents)
    return predictions


def lstm_rollout(params, conditioning: Latents, num_steps: int) -> Latents:
    """Reads the conditioning latents, then predicts ``num_steps`` latents recursively.

    Args:
      params: `LSTMDynamics` parameters.
      conditioning: ``(C, 6)`` encoded latents of the conditioning frames, ``C >= 1``.
      num_steps: frames to predict after the last conditioning frame (static int >= 1).

    Returns:
      ``(num_steps, 6)`` free predictions; prediction ``k`` is for conditioning frame
      ``C - 1 + k + 1``. Each is projected onto S2 x S2 before it is fed back.
    """
    module = LSTMDynamics()

    def read(carry, latent):
        return module.apply({"params": params}, carry, latent)

    carry, outputs = jax.lax.scan(read, LSTMDynamics.initial_carry(conditioning.dtype), conditioning)

    def feed_back(state, _):
        carry, previous = state
        carry, prediction = module.apply({"params": params}, carry, project_latent(previous))
        return (carry, prediction), prediction

    first = outputs[-1]
    _, rest = jax.lax.scan(feed_back, (carry, first), None, length=num_steps - 1)
    return jnp.concatenate([first[None], rest], axis=0)


def neural_ode_rollout(params, initial: Latent, num_steps: int) -> Latents:
    """Integrates ``dz/ds = f(z)`` with RK4, one step a frame.

    Args:
      params: `NeuralODEField` parameters.
      initial: ``(6,)`` latent of the conditioning frame.
      num_steps: frames to advance (static int >= 1).

    Returns:
      ``(num_steps + 1, 6)``: the initial latent, then one free latent per frame.
    """
    field = NeuralODEField()
    term = diffrax.ODETerm(lambda s, z, args: field.apply({"params": params}, z))
    times = jnp.arange(num_steps + 1, dtype=initial.dtype)
    solution = diffrax.diffeqsolve(
        term, RK4(), t0=0.0, t1=float(num_steps), dt0=1.0, y0=initial,
        saveat=diffrax.SaveAt(ts=times), stepsize_controller=diffrax.ConstantStepSize(), max_steps=num_steps,
    )  # fmt: skip
    return solution.ys


def parameter_count(params) -> int:
    """Number of scalars in a parameter tree."""
    return int(sum(leaf.size for leaf in jax.tree.leaves(params)))
