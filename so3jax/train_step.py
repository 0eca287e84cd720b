"""The jitted train and eval steps, the optimiser and the training recipe.

``train_step(state, batch, key) -> (state, metrics)`` is a pure function built by
`make_train_step`: forward pass (`so3jax.model.predict_windows`), weighted loss,
``jax.value_and_grad``, optax update. It never syncs with the host. A non-finite loss
or gradient does not touch the parameters; the step records where it happened
(``state.first_nonfinite_step`` and a bitmask of the culprits) and the host loop raises
at its next log step, so the last good checkpoint stays the last one written.
"""

import dataclasses
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from so3jax import inertia, model, so3
from so3jax.losses import LossWeights

LOSS_TERMS = ("ae", "dyn", "latent_rotation", "latent_momentum", "energy", "latent_vector")
# Bit i of the non-finite mask is LOSS_TERMS[i]; then the weighted total, then the gradient.
TOTAL_BIT = len(LOSS_TERMS)
GRADIENT_BIT = len(LOSS_TERMS) + 1


@dataclasses.dataclass(frozen=True)
class Recipe:
    """How the loss weights and learning rates move over training.

    Attributes:
      weights: full weight of each loss term.
      ae_warmup_steps: steps at the start with every term but ``L_ae`` switched off.
      dynamics_ramp_steps: after the warm-up, steps over which the other terms ramp
        linearly from 0 to their full weight.
      learning_rate_networks: peak Adam learning rate of encoder and decoder.
      learning_rate_dynamics: peak Adam learning rate of the dynamics parameters (the
        inertia, or a baseline's network; the paper's ``learning_rate_dyn``).
      lr_schedule: ``"constant"`` or ``"cosine"`` (to 0 at ``total_steps``).
      lr_warmup_steps: linear learning-rate warm-up steps.
      total_steps: length of the run (for the cosine schedule).
      hold_dynamics: leave the dynamics parameters where they start (the pose-first
        start's fitted ``J``, `so3jax.pose_init`): their group gets no update, and the
        step computes no gradient for them (``grad_norm`` is the trained ones').
      hold_encoder: leave the encoder's parameters where they start (the pose-first
        start's amortised encoder), likewise without their gradient; its batch
        statistics still follow the batches.
    """

    weights: LossWeights = LossWeights()
    ae_warmup_steps: int = 0
    dynamics_ramp_steps: int = 0
    learning_rate_networks: float = 1e-3
    learning_rate_dynamics: float = 1e-3
    lr_schedule: str = "constant"
    lr_warmup_steps: int = 0
    total_steps: int = 1
    hold_dynamics: bool = False
    hold_encoder: bool = False


@flax.struct.dataclass
class TrainState:
    """Everything a run needs to continue exactly where it stopped.

    Attributes:
      step: number of updates applied.
      params: ``{"encoder", "decoder", "inertia"}``.
      batch_stats: running batch-norm statistics.
      opt_state: optax state.
      first_nonfinite_step: ``-1``, or the first step whose loss or gradient was not finite.
      nonfinite_mask: bitmask of `LOSS_TERMS` (and `GRADIENT_BIT`) that were not finite then.
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    first_nonfinite_step: jax.Array
    nonfinite_mask: jax.Array


def _schedule(peak: float, recipe: Recipe) -> optax.Schedule:
    if recipe.lr_schedule == "constant":
        decay = optax.constant_schedule(peak)
    elif recipe.lr_schedule == "cosine":
        decay = optax.cosine_decay_schedule(peak, max(1, recipe.total_steps - recipe.lr_warmup_steps))
    else:
        raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {recipe.lr_schedule!r}")
    if recipe.lr_warmup_steps <= 0:
        return decay
    warmup = optax.linear_schedule(0.0, peak, recipe.lr_warmup_steps)
    return optax.join_schedules([warmup, decay], [recipe.lr_warmup_steps])


def make_optimizer(recipe: Recipe) -> optax.GradientTransformation:
    """Adam with one learning rate for the encoder and decoder, one for the dynamics; a held group gets none.

    Args:
      recipe: learning rates and schedule.

    Returns:
      An `optax.multi_transform` over the top-level keys of the parameter tree; the
      dynamics group is whichever of `so3jax.model.DYNAMICS_PARAMS` the tree holds.
    """
    dynamics_keys = set(model.DYNAMICS_PARAMS.values())

    def labels(params):
        def label(key):
            if key in dynamics_keys:
                return "dynamics"
            return "held" if (key == "encoder" and recipe.hold_encoder) else "networks"

        return {key: label(key) for key in params}

    dynamics = optax.adam(_schedule(recipe.learning_rate_dynamics, recipe))
    groups = {
        "networks": optax.adam(_schedule(recipe.learning_rate_networks, recipe)),
        "dynamics": optax.set_to_zero() if recipe.hold_dynamics else dynamics,
    }
    if recipe.hold_encoder:  # a group only when used: other runs' optimiser state keeps its shape
        groups["held"] = optax.set_to_zero()
    return optax.multi_transform(groups, labels)


def held_parameter_keys(recipe: Recipe) -> frozenset[str]:
    """The top-level parameter keys the recipe holds where they start (`make_optimizer`)."""
    held = {"encoder"} if recipe.hold_encoder else set()
    return frozenset(held | (set(model.DYNAMICS_PARAMS.values()) if recipe.hold_dynamics else set()))


def loss_weights_at(step: jax.Array, recipe: Recipe) -> LossWeights:
    """The weights in force at ``step``: warm-up, then a linear ramp, then full."""
    ramp = jnp.clip((step - recipe.ae_warmup_steps + 1) / max(1, recipe.dynamics_ramp_steps), 0.0, 1.0)
    ramp = jnp.where(step < recipe.ae_warmup_steps, 0.0, ramp)
    full = recipe.weights
    return LossWeights(
        ae=full.ae, dyn=full.dyn * ramp, latent_rotation=full.latent_rotation * ramp,
        latent_momentum=full.latent_momentum * ramp, energy=full.energy * ramp,
        latent_vector=full.latent_vector * ramp,
    )  # fmt: skip


def init_train_state(spec: model.ModelSpec, optimizer: optax.GradientTransformation, *, key: jax.Array) -> TrainState:
    """A fresh state: initial networks, isotropic inertia, empty optimiser moments."""
    variables = model.init_variables(spec, key=key)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=variables["params"],
        batch_stats=variables["batch_stats"],
        opt_state=optimizer.init(variables["params"]),
        first_nonfinite_step=jnp.full((), -1, jnp.int32),
        nonfinite_mask=jnp.zeros((), jnp.int32),
    )


def diagnostics(prediction: model.WindowPrediction) -> dict[str, jax.Array]:
    """Quantities that show the known failure modes (static latent, incoherent encodings).

    Returns:
      ``encoded_rad_per_frame`` (mean angle between consecutive encodings) and
      ``max_encoded_rad_per_frame``; for the Lie-Poisson model also the learned
      ``inverse_inertia`` and the ``normalised_moments`` of ``J`` (sorted eigenvalues
      over their sum).
    """
    encoded = prediction.encoded_rotations
    speeds = so3.rotation_angle(jnp.swapaxes(encoded[:, :-1], -1, -2) @ encoded[:, 1:])
    values = {"encoded_rad_per_frame": jnp.mean(speeds), "max_encoded_rad_per_frame": jnp.max(speeds)}
    if prediction.inverse_inertia is not None:
        values["inverse_inertia"] = prediction.inverse_inertia
        values["normalised_moments"] = inertia.normalised_principal_moments(jnp.linalg.inv(prediction.inverse_inertia))
    return values


def make_train_step(spec: model.ModelSpec, optimizer: optax.GradientTransformation, recipe: Recipe):
    """Builds ``train_step(state, batch, key) -> (state, metrics)`` (not yet jitted).

    Args:
      spec: the model.
      optimizer: from `make_optimizer`.
      recipe: loss-weight schedule.

    Returns:
      The pure step; ``batch`` is ``(B, spec.context_frames + tau, H, W, 3)`` float frames
      in [0, 1] (`so3jax.model.predict_windows`). ``key`` is
      accepted for stochastic recipes and is unused by the paper's deterministic model.
    """

    held = held_parameter_keys(recipe)

    def loss_fn(params, batch_stats, windows, weights):
        # A held group's update is zero whatever its gradient (`make_optimizer`), so its
        # gradient is not computed: behind `stop_gradient` the encoder's backward pass and
        # the rollout's (both held in the pose-first fine-tuning) are never traced. The
        # losses and the trained parameters' gradients are the same.
        params = {key: jax.lax.stop_gradient(value) if key in held else value for key, value in params.items()}
        variables = {"params": params, "batch_stats": batch_stats}
        prediction, new_stats = model.predict_windows(spec, variables, windows, train=True)
        terms = model.loss_terms(model.predicted_frames(spec, windows), prediction)
        return model.total_loss(terms, weights), (terms, new_stats, prediction)

    def train_step(state: TrainState, batch: jax.Array, key: jax.Array) -> tuple[TrainState, dict]:
        del key
        weights = loss_weights_at(state.step, recipe)
        (total, (terms, new_stats, prediction)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.batch_stats, batch, weights
        )
        updates, new_opt_state = optimizer.update(grads, state.opt_state, state.params)
        new_params = optax.apply_updates(state.params, updates)
        grad_norm = optax.tree.norm(grads)
        term_finite = jnp.stack([jnp.isfinite(terms[name]) for name in LOSS_TERMS])
        finite = jnp.all(term_finite) & jnp.isfinite(total) & jnp.isfinite(grad_norm)
        mask = (
            jnp.sum(jnp.where(term_finite, 0, 2 ** jnp.arange(len(LOSS_TERMS))))
            + jnp.where(jnp.isfinite(total), 0, 2**TOTAL_BIT)
            + jnp.where(jnp.isfinite(grad_norm), 0, 2**GRADIENT_BIT)
        )
        keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)  # noqa: E731
        first_bad = (state.first_nonfinite_step < 0) & ~finite
        new_state = TrainState(
            step=state.step + 1,
            params=keep(new_params, state.params),
            batch_stats=keep(new_stats, state.batch_stats),
            opt_state=keep(new_opt_state, state.opt_state),
            first_nonfinite_step=jnp.where(first_bad, state.step, state.first_nonfinite_step),
            nonfinite_mask=jnp.where(first_bad, mask.astype(jnp.int32), state.nonfinite_mask),
        )
        metrics = {"total": total, "grad_norm": grad_norm, **terms, **diagnostics(prediction)}
        metrics.update({f"weight_{name}": getattr(weights, name) for name in LOSS_TERMS})
        return new_state, metrics

    return train_step


def make_eval_step(spec: model.ModelSpec, recipe: Recipe):
    """Builds ``eval_step(state, batch) -> metrics`` with running batch statistics.

    The total uses the full weights of the recipe, so validation losses of different
    steps compare with each other.
    """

    def eval_step(state: TrainState, batch: jax.Array) -> dict:
        variables = {"params": state.params, "batch_stats": state.batch_stats}
        prediction, _ = model.predict_windows(spec, variables, batch, train=False)
        terms = model.loss_terms(model.predicted_frames(spec, batch), prediction)
        return {"total": model.total_loss(terms, recipe.weights), **terms}

    return eval_step


def nonfinite_culprits(mask: int) -> list[str]:
    """Names of the loss terms (or ``"gradient"``) set in a non-finite bitmask."""
    names = [name for bit, name in enumerate(LOSS_TERMS) if mask & (1 << bit)]
    names += ["total (weighted)"] if mask & (1 << TOTAL_BIT) else []
    return names + (["gradient"] if mask & (1 << GRADIENT_BIT) else [])


def true_rad_per_frame(rotations) -> float:
    """Mean angle between consecutive ground-truth rotations ``(N, T, 3, 3)``, host side."""
    relative = jnp.swapaxes(rotations[:, :-1], -1, -2) @ rotations[:, 1:]
    return float(jnp.mean(so3.rotation_angle(relative)))
