"""Training windows: trajectory splits, a resumable batch order, on-device gathering.

A dataset of ``N`` trajectories of ``T`` frames gives ``T - tau + 1`` sliding windows
of ``tau`` frames per trajectory (stride 1). Splits are by trajectory, never by window,
so no frame of a test trajectory is ever seen in training.

The batch order is a pure function of ``(seed, step)``: the window indices of all
epochs, each epoch an independent permutation, are laid end to end and cut into batches
of ``B``. An epoch's last partial batch is completed by the next epoch's first windows,
so shapes stay static and no window is ever dropped, and a resumed run draws exactly the
batches that an uninterrupted one would.

A curriculum over the window length (`parse_curriculum`, `CurriculumOrder`) trains on
short windows first and longer ones later; each stage has its own such order, so the
batches stay a pure function of the step.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, UInt8


def split_trajectories(
    num_trajectories: int, *, test_fraction: float, val_fraction: float, seed: int
) -> dict[str, np.ndarray]:
    """Seeded split of trajectory indices into train, val and test.

    Args:
      num_trajectories: ``N``.
      test_fraction: share of trajectories held out for testing.
      val_fraction: share held out for validation (model selection).
      seed: seed of the permutation.

    Returns:
      ``{"train", "val", "test"}`` -> sorted int arrays that partition ``range(N)``.

    Raises:
      ValueError: fractions outside [0, 1) or leaving no training trajectory.
    """
    if not (0 <= test_fraction < 1 and 0 <= val_fraction < 1 and test_fraction + val_fraction < 1):
        raise ValueError(
            f"test_fraction ({test_fraction}) and val_fraction ({val_fraction}) must be in [0, 1) with sum < 1"
        )
    order = np.random.default_rng(seed).permutation(num_trajectories)
    num_test = int(round(test_fraction * num_trajectories))
    num_val = int(round(val_fraction * num_trajectories))
    if num_trajectories - num_test - num_val < 1:
        raise ValueError(
            f"{num_trajectories} trajectories leave none for training with test {test_fraction}, val {val_fraction}"
        )
    return {
        "test": np.sort(order[:num_test]),
        "val": np.sort(order[num_test : num_test + num_val]),
        "train": np.sort(order[num_test + num_val :]),
    }


class WindowOrder:
    """Deterministic, resumable order of ``(trajectory, start)`` windows.

    Args:
      num_trajectories: trajectories in the split being sampled.
      num_frames: frames per trajectory ``T``.
      seq_len: window length ``tau``.
      batch_size: windows per batch ``B``.
      seed: seed of the epoch permutations.
    """

    def __init__(self, num_trajectories: int, num_frames: int, seq_len: int, batch_size: int, seed: int):
        if seq_len > num_frames:
            raise ValueError(f"seq_len {seq_len} is longer than the trajectories ({num_frames} frames)")
        self.windows_per_trajectory = num_frames - seq_len + 1
        self.num_windows = num_trajectories * self.windows_per_trajectory
        self.batch_size = batch_size
        self.seed = seed

    @functools.lru_cache(maxsize=4)  # noqa: B019 - few instances, each lives for a whole run
    def _epoch(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.seed, epoch]).permutation(self.num_windows)

    def steps_per_epoch(self) -> float:
        """Batches per pass over the windows (fractional: batches straddle epochs)."""
        return self.num_windows / self.batch_size

    def batch(self, step: int) -> np.ndarray:
        """The windows of batch ``step``.

        Args:
          step: zero-based step number.

        Returns:
          ``(B, 2)`` int32 array of ``(trajectory index within the split, start frame)``.
        """
        begin = step * self.batch_size
        flat = []
        while len(flat) < self.batch_size:
            epoch, offset = divmod(begin + len(flat), self.num_windows)
            take = min(self.batch_size - len(flat), self.num_windows - offset)
            flat.extend(self._epoch(epoch)[offset : offset + take])
        flat = np.asarray(flat)
        return np.stack(divmod(flat, self.windows_per_trajectory), axis=-1).astype(np.int32)


def parse_curriculum(
    text: str, seq_len: int, field: str = "config.recipe.seq_len_curriculum", *, conditioning: int = 2
) -> tuple:
    """``"0:5,1500:10"`` -> ``((0, 5), (1500, 10))``: windows of 5 frames from step 0, 10 from 1500.

    Args:
      text: comma-separated ``start_step:seq_len`` stages, the first at step 0; empty
        for one stage of ``seq_len`` frames.
      seq_len: the window length without a curriculum.
      field: the config field, for error messages.
      conditioning: frames a window's initial state reads (``ModelSpec.initial_state_frames``);
        every stage needs one more to predict.

    Returns:
      ``((start_step, seq_len), ...)``, start steps strictly increasing from 0.

    Raises:
      ValueError: naming the field and what is wrong with it.
    """
    if not text.strip():
        return ((0, int(seq_len)),)
    stages = []
    for item in text.split(","):
        try:
            start, length = (int(part) for part in item.split(":"))
        except ValueError:
            raise ValueError(f"{field}: {item!r} is not 'start_step:seq_len' (e.g. '0:5,1500:10')") from None
        if length < conditioning + 1:
            raise ValueError(
                f"{field}: seq_len {length} is below {conditioning + 1} ({conditioning} frames condition, 1 is predicted)"
            )
        stages.append((start, length))
    starts = [start for start, _ in stages]
    if starts[0] != 0 or any(b <= a for a, b in zip(starts, starts[1:], strict=False)):
        raise ValueError(f"{field}: stages must start at step 0 and increase strictly, got steps {starts}")
    return tuple(stages)


class CurriculumOrder:
    """A `WindowOrder` per curriculum stage: the windows and their length at each step.

    Stage ``k`` draws ``WindowOrder(..., seed=seed + k).batch(step - start_k)``, so a
    one-stage curriculum is exactly ``WindowOrder(..., seed)``.

    Args:
      stages: ``((start_step, seq_len), ...)`` from `parse_curriculum`.
      num_trajectories, num_frames, batch_size, seed: as `WindowOrder`.
    """

    def __init__(self, stages, num_trajectories: int, num_frames: int, batch_size: int, seed: int):
        self.stages = tuple(stages)
        self.orders = [
            WindowOrder(num_trajectories, num_frames, length, batch_size, seed=seed + k)
            for k, (_, length) in enumerate(self.stages)
        ]

    def _stage(self, step: int) -> int:
        return max(k for k, (start, _) in enumerate(self.stages) if start <= step)

    def seq_len(self, step: int) -> int:
        """The window length at ``step``."""
        return self.stages[self._stage(step)][1]

    def batch(self, step: int) -> np.ndarray:
        """The ``(B, 2)`` windows of ``step`` (`WindowOrder.batch` of its stage)."""
        k = self._stage(step)
        return self.orders[k].batch(step - self.stages[k][0])

    def steps_per_epoch(self) -> float:
        """Batches per pass over the first stage's windows."""
        return self.orders[0].steps_per_epoch()


def all_windows(num_trajectories: int, num_frames: int, seq_len: int, stride: int = 1) -> np.ndarray:
    """Every ``(trajectory, start)`` window in order, e.g. for evaluation.

    Args:
      num_trajectories: trajectories in the split.
      num_frames: frames per trajectory.
      seq_len: window length.
      stride: step between window starts.

    Returns:
      ``(num_windows, 2)`` int32 array.
    """
    starts = np.arange(0, num_frames - seq_len + 1, stride)
    grid = np.stack(np.meshgrid(np.arange(num_trajectories), starts, indexing="ij"), axis=-1)
    return grid.reshape(-1, 2).astype(np.int32)


def gather_windows(
    images: UInt8[Array, "n t h w 3"], index: Int[Array, "b 2"], seq_len: int
) -> Float[Array, "b tau h w 3"]:
    """Cuts windows out of device-resident trajectories and scales them to [0, 1].

    Args:
      images: ``(N, T, H, W, 3)`` uint8 frames.
      index: ``(B, 2)`` ``(trajectory, start)`` pairs.
      seq_len: window length ``tau`` (static).

    Returns:
      ``(B, tau, H, W, 3)`` float32 frames in [0, 1].
    """

    def one(row):
        window = jax.lax.dynamic_slice_in_dim(images[row[0]], row[1], seq_len, axis=0)
        return window.astype(jnp.float32) / 255.0

    return jax.vmap(one)(index)
