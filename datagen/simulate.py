"""Initial conditions and two simulators of the free rigid body behind one interface.

Both simulators integrate, in float64, from ``(R0, Pi0)`` for ``num_frames - 1`` frame
intervals of length ``dt`` (each split into ``substeps`` RK4 steps) and return the
body-to-world rotations ``R_t`` and body-frame angular momenta ``Pi_t`` of every frame,
frame 0 being the initial condition:

* ``"mujoco"``: MuJoCo's own physics. A free joint, zero gravity, the body's full
  inertia tensor as MuJoCo computes it from the geoms, MuJoCo's RK4 integrator (its
  Euler and implicit integrators drift by percents over 100 steps here). MuJoCo's state
  is ``qvel``, whose angular part is the body-frame angular velocity ``Omega``; the
  momentum is ``Pi = J Omega``.
* ``"lie_poisson"``: `so3jax.dynamics.rollout`, the Lie-Poisson equation
  ``dPi/dt = Pi x J^-1 Pi`` with quaternion kinematics, RK4.

They share no code: MuJoCo integrates ``Omega`` from its mass matrix and Coriolis
forces, and the orientation by its own quaternion update; so3jax integrates ``Pi`` and
``dq/dt = 1/2 Q(Omega) q``. As ``Omega = J^-1 Pi`` is linear and RK4 commutes with
linear changes of variables, their momenta agree to rounding (~1e-14) and their
orientations to RK4's error (~1e-7 to 1e-5 rad over 100 frames): each checks the
other, including MuJoCo's inertia from the geoms (tests/test_datagen_simulate.py,
BUILD_NOTES.md).
"""

import dataclasses
import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mujoco_rollout

from datagen import scene
from so3jax import dynamics, inertia, so3

SIMULATORS = ("mujoco", "lie_poisson")


class Trajectories(NamedTuple):
    """Simulated frames of ``N`` trajectories, float64 numpy arrays.

    Attributes:
      rotations: ``(N, T, 3, 3)`` body-to-world rotations.
      angular_momentum: ``(N, T, 3)`` body-frame angular momenta.
    """

    rotations: np.ndarray
    angular_momentum: np.ndarray


def uniform_quaternions(rng: np.random.Generator, count: int) -> np.ndarray:
    """Unit quaternions uniform on S3, i.e. rotations uniform (Haar) on SO(3).

    A standard normal 4-vector is isotropic, so its direction is uniform on S3; the map
    S3 -> SO(3) is a 2:1 local isometry, so it carries the uniform measure to Haar's.

    Args:
      rng: the random generator.
      count: how many.

    Returns:
      ``(count, 4)`` unit quaternions ``(w, x, y, z)`` with ``w >= 0``.
    """
    q = rng.standard_normal((count, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)


def uniform_unit_vectors(rng: np.random.Generator, count: int) -> np.ndarray:
    """Unit vectors uniform on the sphere S2 (normalised isotropic Gaussians).

    Args:
      rng: the random generator.
      count: how many.

    Returns:
      ``(count, 3)`` unit vectors.
    """
    v = rng.standard_normal((count, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotations_from_quaternions(quaternions: np.ndarray) -> np.ndarray:
    """`so3jax.so3.quaternion_to_rotation` in float64 on numpy arrays.

    Args:
      quaternions: ``(..., 4)`` quaternions ``(w, x, y, z)``.

    Returns:
      ``(..., 3, 3)`` float64 body-to-world rotations.
    """
    with jax.enable_x64(True):
        return np.asarray(so3.quaternion_to_rotation(jnp.asarray(quaternions, dtype=jnp.float64)))


def initial_conditions(seed: int, count: int, momentum_norm: float) -> tuple[np.ndarray, np.ndarray]:
    """``(R0, Pi0)`` ~ Uniform(SO(3) x S2), ``|Pi0| = momentum_norm``, seeded per trajectory.

    Trajectory ``i`` draws from its own stream, child ``i`` of
    ``numpy.random.SeedSequence(seed)``; so it does not depend on ``count`` (a small
    dataset is a prefix of a large one with the same seed) nor on any worker split.

    Args:
      seed: the dataset seed.
      count: number of trajectories ``N``.
      momentum_norm: ``|Pi0|``.

    Returns:
      ``(q0, pi0)``: ``(N, 4)`` initial quaternions and ``(N, 3)`` body-frame momenta.
    """
    quaternions = np.empty((count, 4))
    momenta = np.empty((count, 3))
    for index, child in enumerate(np.random.SeedSequence(seed).spawn(count)):
        rng = np.random.default_rng(child)
        quaternions[index] = uniform_quaternions(rng, 1)[0]
        momenta[index] = momentum_norm * uniform_unit_vectors(rng, 1)[0]
    return quaternions, momenta


def invariant_drift(trajectories: Trajectories, inverse_inertia: np.ndarray) -> dict[str, float]:
    """Largest relative drift of the energy, of ``|Pi|`` and of ``R Pi`` over all frames.

    Args:
      trajectories: simulated frames.
      inverse_inertia: ``(3, 3)`` ``J^-1``.

    Returns:
      JSON-ready dict of the three drifts, each relative to its frame-0 value.
    """
    pi = trajectories.angular_momentum
    energy = 0.5 * np.einsum("nti,ij,ntj->nt", pi, inverse_inertia, pi)
    norm = np.linalg.norm(pi, axis=-1)
    world = np.einsum("ntij,ntj->nti", trajectories.rotations, pi)
    return {
        "max_relative_energy_drift": float(np.max(np.abs(energy / energy[:, :1] - 1))),
        "max_relative_casimir_drift": float(np.max(np.abs(norm / norm[:, :1] - 1))),
        "max_relative_world_momentum_drift": float(np.max(np.linalg.norm(world - world[:, :1], axis=-1) / norm[:, :1])),
    }


@functools.partial(jax.jit, static_argnames=("num_steps",))
def _batched_rollout(q0, pi0, inverse_inertia, step, *, num_steps):
    # Module level so that repeated calls with the same shapes reuse one compilation.
    def one_trajectory(q, pi):
        return dynamics.rollout(q, pi, inverse_inertia, step, num_steps)

    return jax.vmap(one_trajectory)(q0, pi0)


@dataclasses.dataclass(frozen=True)
class LiePoissonSimulator:
    """The so3jax Lie-Poisson rollout, vmapped over trajectories, in float64.

    Attributes:
      inverse_inertia: ``(3, 3)`` body-frame ``J^-1``.
      allow_nonphysical_inertia: integrate a ``J^-1`` that is not positive definite
        (the paper's cube) with a warning instead of refusing it.
    """

    inverse_inertia: np.ndarray
    allow_nonphysical_inertia: bool = False
    name: str = "lie_poisson"

    def validate(self) -> None:
        """Refuses an indefinite ``J^-1`` (unless allowed); warns on a non-physical one.

        Raises:
          ValueError: from `so3jax.inertia.validate_inverse_inertia`.

        Warns:
          NonPhysicalInertiaWarning: the triangle inequality fails, or an indefinite
            tensor was allowed.
        """
        try:
            inertia.validate_inverse_inertia(self.inverse_inertia, name="the Lie-Poisson simulator's J^-1")
        except ValueError as error:
            if not self.allow_nonphysical_inertia:
                raise ValueError(f"{error}. Set allow_nonphysical_inertia=True to integrate it anyway") from error
            warnings.warn(f"integrating anyway: {error}", inertia.NonPhysicalInertiaWarning, stacklevel=2)

    def simulate(
        self, q0: np.ndarray, pi0: np.ndarray, *, dt: float, num_frames: int, substeps: int = 1
    ) -> Trajectories:
        """Integrates every trajectory; see the module docstring.

        Args:
          q0: ``(N, 4)`` initial quaternions.
          pi0: ``(N, 3)`` initial body momenta.
          dt: time between frames.
          num_frames: frames per trajectory ``T``, the initial one included.
          substeps: RK4 steps per frame interval.

        Returns:
          `Trajectories` with ``T`` frames each.
        """
        self.validate()
        with jax.enable_x64(True):
            states = _batched_rollout(
                jnp.asarray(q0, jnp.float64),
                jnp.asarray(pi0, jnp.float64),
                jnp.asarray(self.inverse_inertia, jnp.float64),
                dt / substeps,
                num_steps=(num_frames - 1) * substeps,
            )
            q = np.asarray(states.q)[:, ::substeps]
            pi = np.asarray(states.pi)[:, ::substeps]
        return Trajectories(rotations_from_quaternions(q), pi)


@dataclasses.dataclass(frozen=True)
class MujocoSimulator:
    """MuJoCo's physics on the body's MJCF, rolled out by ``mujoco.rollout`` threads.

    Attributes:
      scene_xml: MJCF from `datagen.scene.scene_xml` (its timestep is replaced).
      num_threads: rollout threads; results do not depend on it (one MjData a trajectory
        at a time, no shared state).
    """

    scene_xml: str
    num_threads: int = 1
    name: str = "mujoco"

    def model(self, timestep: float) -> mujoco.MjModel:
        """Compiles the scene with the given timestep.

        Args:
          timestep: MuJoCo's physics step.

        Returns:
          The compiled model.

        Raises:
          ValueError: MuJoCo refuses the model (e.g. a non-physical inertia).
        """
        model = mujoco.MjModel.from_xml_string(self.scene_xml)
        model.opt.timestep = timestep
        return model

    def simulate(
        self, q0: np.ndarray, pi0: np.ndarray, *, dt: float, num_frames: int, substeps: int = 1
    ) -> Trajectories:
        """Integrates every trajectory; see the module docstring.

        Args:
          q0: ``(N, 4)`` initial quaternions.
          pi0: ``(N, 3)`` initial body momenta.
          dt: time between frames.
          num_frames: frames per trajectory ``T``, the initial one included.
          substeps: MuJoCo RK4 steps a frame interval.

        Returns:
          `Trajectories` with ``T`` frames each; ``Pi = J Omega`` with MuJoCo's ``J``.
        """
        model = self.model(dt / substeps)
        body_inertia = mujoco_body_inertia(model)
        omega0 = np.linalg.solve(body_inertia, pi0.T).T
        data = mujoco.MjData(model)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        initial_state = np.empty((len(q0), mujoco.mj_stateSize(model, spec)))
        for index in range(len(q0)):
            mujoco.mj_resetData(model, data)
            data.qpos[3:7] = q0[index]
            data.qvel[3:6] = omega0[index]
            mujoco.mj_getState(model, data, initial_state[index], spec)
        threads = max(1, int(self.num_threads))
        with mujoco_rollout.Rollout(nthread=threads if threads > 1 else 0) as runner:
            states, _ = runner.rollout(
                model,
                [mujoco.MjData(model) for _ in range(threads)],
                initial_state,
                nstep=(num_frames - 1) * substeps,
            )
        # FULLPHYSICS is (time, qpos[7], qvel[6], ...); keep every substeps-th step.
        states = states[:, substeps - 1 :: substeps]
        q = np.concatenate([q0[:, None], states[:, :, 4:8]], axis=1)
        # Frame 0 is the initial condition itself, not J (J^-1 Pi0) with its rounding.
        pi = np.concatenate([pi0[:, None], states[:, :, 11:14] @ body_inertia.T], axis=1)
        return Trajectories(rotations_from_quaternions(q), pi)


def mujoco_body_inertia(model: mujoco.MjModel, body: int = 1) -> np.ndarray:
    """A body's inertia tensor about its centre of mass, in its own frame, from MuJoCo.

    MuJoCo stores the principal moments ``body_inertia`` and the rotation ``body_iquat``
    from the body frame to the principal frame: ``J = Q diag(moments) Q^T``.

    Args:
      model: compiled model.
      body: body index (1 is the first body after the world).

    Returns:
      ``(3, 3)`` inertia tensor.
    """
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, model.body_iquat[body])
    rotation = rotation.reshape(3, 3)
    return rotation @ np.diag(model.body_inertia[body]) @ rotation.T


def make_simulator(
    name: str,
    preset: scene.Preset,
    *,
    num_threads: int = 1,
    allow_nonphysical_inertia: bool = False,
) -> LiePoissonSimulator | MujocoSimulator:
    """The simulator called ``name`` for a preset, validated before any work.

    MuJoCo simulates only physical bodies: a mass-distribution preset as MuJoCo computes
    it from the geoms; a tensor given directly (the paper's) is checked with
    `so3jax.inertia.validate_inertia(strict=True)` first, because MuJoCo's compiler
    rejects non-physical tensors too, with a terser message.

    Args:
      name: one of `SIMULATORS`.
      preset: the dataset preset.
      num_threads: MuJoCo rollout threads.
      allow_nonphysical_inertia: see `LiePoissonSimulator`.

    Returns:
      The simulator.

    Raises:
      ValueError: unknown simulator, or an inertia the simulator cannot integrate.
    """
    if name == "lie_poisson":
        simulator = LiePoissonSimulator(preset.inverse_inertia, allow_nonphysical_inertia)
        simulator.validate()
        return simulator
    if name != "mujoco":
        raise ValueError(f"unknown simulator {name!r}; known simulators: {', '.join(SIMULATORS)}")
    if preset.inertia_source == "mass distribution":
        return MujocoSimulator(scene.scene_xml(preset.body), num_threads=num_threads)
    try:
        inertia.validate_inverse_inertia(preset.inverse_inertia, name=f"preset {preset.name}'s J^-1", strict=True)
    except ValueError as error:
        raise ValueError(
            f"the MuJoCo simulator needs a physical inertia and MuJoCo's compiler refuses this one: {error}. "
            "Use simulator='lie_poisson' for the paper's tensors"
        ) from error
    return MujocoSimulator(scene.scene_xml(preset.body, inertia=preset.inertia), num_threads=num_threads)
