"""so3jax.windows: splits, the resumable batch order, on-device gathering."""

import jax.numpy as jnp
import numpy as np
import pytest

from so3jax import windows


def test_split_partitions_trajectories_and_is_seeded():
    splits = windows.split_trajectories(1000, test_fraction=0.2, val_fraction=0.1, seed=17)
    assert {name: len(index) for name, index in splits.items()} == {"test": 200, "val": 100, "train": 700}
    union = np.concatenate(list(splits.values()))
    np.testing.assert_array_equal(np.sort(union), np.arange(1000))
    again = windows.split_trajectories(1000, test_fraction=0.2, val_fraction=0.1, seed=17)
    other = windows.split_trajectories(1000, test_fraction=0.2, val_fraction=0.1, seed=18)
    np.testing.assert_array_equal(again["test"], splits["test"])
    assert not np.array_equal(other["test"], splits["test"])


@pytest.mark.parametrize(("test", "val"), [(0.6, 0.4), (-0.1, 0.1), (1.0, 0.0)])
def test_split_refuses_fractions_that_leave_no_training_data(test, val):
    with pytest.raises(ValueError, match="fraction"):
        windows.split_trajectories(10, test_fraction=test, val_fraction=val, seed=0)


def test_window_order_covers_every_window_once_per_epoch_without_dropping_the_tail():
    # 3 trajectories x (12 - 4 + 1) = 27 windows in batches of 4: 27 is not a multiple of 4.
    order = windows.WindowOrder(num_trajectories=3, num_frames=12, seq_len=4, batch_size=4, seed=5)
    stream = np.concatenate([order.batch(step) for step in range(27)])  # 108 windows = 4 epochs
    assert stream.shape == (108, 2)
    for epoch in range(4):
        seen = {tuple(w) for w in stream[27 * epoch : 27 * (epoch + 1)]}
        assert seen == {(t, s) for t in range(3) for s in range(9)}
    # A batch straddling the epoch boundary exists and is full-sized.
    assert order.batch(6).shape == (4, 2)
    # Resumability: the batch of a step does not depend on what was asked before.
    fresh = windows.WindowOrder(num_trajectories=3, num_frames=12, seq_len=4, batch_size=4, seed=5)
    np.testing.assert_array_equal(fresh.batch(13), order.batch(13))


def test_all_windows_and_gather_cut_the_right_frames():
    num_trajectories, num_frames = 3, 7
    # Frame value encodes (trajectory, time), so a gathered window says where it came from.
    images = np.zeros((num_trajectories, num_frames, 2, 2, 3), np.uint8)
    for trajectory in range(num_trajectories):
        for time in range(num_frames):
            images[trajectory, time] = 10 * trajectory + time
    index = windows.all_windows(num_trajectories, num_frames, seq_len=3, stride=2)
    assert index.shape == (3 * 3, 2)
    gathered = np.asarray(windows.gather_windows(jnp.asarray(images), jnp.asarray(index), 3))
    assert gathered.dtype == np.float32 and gathered.shape == (9, 3, 2, 2, 3)
    for row, (trajectory, start) in enumerate(index):
        np.testing.assert_allclose(gathered[row, :, 0, 0, 0] * 255, 10 * trajectory + start + np.arange(3), rtol=1e-6)


def test_a_curriculum_switches_window_length_at_its_steps_and_one_stage_is_the_plain_order():
    stages = windows.parse_curriculum("0:3,4:6", seq_len=10)
    assert stages == ((0, 3), (4, 6))
    order = windows.CurriculumOrder(stages, num_trajectories=5, num_frames=12, batch_size=4, seed=3)
    assert [order.seq_len(step) for step in range(7)] == [3, 3, 3, 3, 6, 6, 6]
    np.testing.assert_array_equal(order.batch(2), windows.WindowOrder(5, 12, 3, 4, seed=3).batch(2))
    # Stage 1 starts its own order at its first step; its windows fit 6 frames.
    np.testing.assert_array_equal(order.batch(5), windows.WindowOrder(5, 12, 6, 4, seed=4).batch(1))
    assert order.batch(5)[:, 1].max() <= 12 - 6
    plain = windows.CurriculumOrder(windows.parse_curriculum("", seq_len=5), 5, 12, 4, seed=3)
    for step in (0, 7, 30):
        np.testing.assert_array_equal(plain.batch(step), windows.WindowOrder(5, 12, 5, 4, seed=3).batch(step))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("5:3", "must start at step 0"),
        ("0:3,0:5", "increase strictly"),
        ("0:2", "below 3"),
        ("0-5", "start_step:seq_len"),
    ],
)
def test_a_bad_curriculum_is_named(text, message):
    with pytest.raises(ValueError, match=f"seq_len_curriculum.*{message}"):
        windows.parse_curriculum(text, seq_len=5)
