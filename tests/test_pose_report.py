"""experiments.pose_report: how a stage's misses gather in a few trajectories."""

import numpy as np

from experiments import pose_report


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
