"""experiments.pose_report: how a stage's misses gather in a few trajectories."""

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats
from scipy.spatial.transform import Rotation as ScipyRotation

from experiments import pose_report
from so3jax import splats


def test_concentration_counts_the_misses_of_the_worst_trajectories():
    angles = np.full((20, 5), 0.05)
    angles[3] = 3.0  # one trajectory wholly in another mode: 5 misses, the worst mean
    angles[7, :2] = 0.5  # two misses in the second worst
    angles[11, 0] = 0.3  # one in a trajectory whose mean is below the second worst's
    figures = pose_report.concentration(angles, worst=0.1)  # the 2 worst of 20
    assert figures["worst_trajectory_mean_rad"] == 3.0
    assert figures["share_of_misses_in_worst"] == 7 / 8
    assert np.isnan(pose_report.concentration(np.full((4, 3), 0.1))["share_of_misses_in_worst"])
    # ceil: a tenth of 5 trajectories is one.
    assert pose_report.concentration(angles[:5], worst=0.1)["share_of_misses_in_worst"] == 1.0


def test_rank_correlation_is_spearmans():
    rng = np.random.default_rng(0)
    first, second = rng.normal(size=30), rng.normal(size=30)
    second[:10] += 3 * first[:10]
    assert np.isclose(pose_report.rank_correlation(first, second), stats.spearmanr(first, second).statistic)
    assert np.isclose(pose_report.rank_correlation(first, np.exp(first)), 1.0)


def test_photometric_check_finds_labels_off_by_a_turn_the_body_can_show():
    # An asymmetric body, trajectories rendered at their true poses; two are labelled a
    # half turn off about the view axis and one slightly off, the rest exactly.
    body = splats.init_splat_body(24, key=jax.random.PRNGKey(3), extent=0.5, size=0.15)
    camera = splats.Camera(distance=3.6, fovy_degrees=30.0)
    truth = ScipyRotation.random(6 * 4, random_state=1).as_matrix().reshape(6, 4, 3, 3)
    frames = np.asarray(splats.render_many(body, jnp.asarray(truth.reshape(-1, 3, 3), jnp.float32), camera, 16))
    frames = np.round(255 * frames).astype(np.uint8).reshape(6, 4, 16, 16, 3)
    turn = ScipyRotation.from_rotvec([0.0, 0.0, np.pi]).as_matrix()
    labels = truth.copy()
    labels[[1, 4]] = turn @ truth[[1, 4]]
    labels[2] = ScipyRotation.from_rotvec([0.05, 0.0, 0.0]).as_matrix() @ truth[2]
    angles = np.zeros((6, 4))
    angles[[1, 4]], angles[2] = np.pi, 0.05
    check = pose_report.photometric_check(frames, labels, body, camera, angles, worst=0.34, chunk=4)
    mse = np.asarray(check["trajectory_mse"])
    assert mse.shape == (6,)
    assert np.all(mse[[0, 3, 5]] < 1e-5)  # the uint8 rounding alone
    assert np.all(mse[[1, 4]] > 10 * mse[2]) and mse[2] > mse[[0, 3, 5]].max()
    assert check["share_of_misses_in_worst_fitting"] == 1.0  # the 2 worst-fitting hold all 8 misses
    assert check["rank_correlation"] > 0.7
