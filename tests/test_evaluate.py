"""so3jax.evaluate, so3jax.report, experiments.evaluate and experiments.table.

The rollout protocol against hand computations, then one tiny trained test-config run
evaluated end to end through the command lines.
"""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation as ScipyRotation

from so3jax import evaluate, model, report

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROTOCOL = evaluate.Protocol(first_scored_frame=9, horizon=4)


def _images(num=5, frames=14, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(num, frames, 28, 28, 3), dtype=np.uint8)


def test_a_model_that_returns_the_truth_scores_zero_and_the_reference_rows_match_by_hand(monkeypatch):
    def oracle(spec, variables, frames, protocol):
        first, count = protocol.first_scored_frame, protocol.num_frames
        eye = jnp.broadcast_to(jnp.eye(3), (protocol.horizon, 3, 3))
        return evaluate.TrajectoryRollout(
            predictions=frames[first:count], reconstructions=0.5 * frames[first:count],
            encoded_rotations=jnp.broadcast_to(jnp.eye(3), (count, 3, 3)), predicted_rotations=eye,
            predicted_momenta=jnp.zeros((protocol.horizon + 2, 3)),
        )  # fmt: skip

    monkeypatch.setattr(evaluate, "rollout_trajectory", oracle)
    images = _images()
    mean_image = np.full((28, 28, 3), 0.25, np.float32)
    result = evaluate.evaluate_split(model.ModelSpec(), {}, images, mean_image, PROTOCOL, chunk=2, show_progress=False)
    frames = images.astype(np.float64) / 255.0
    scored = frames[:, 9:13]
    np.testing.assert_array_equal(result.per_step_mse["prediction"], 0.0)
    repeat = np.mean((scored - frames[:, 8:9]) ** 2, axis=(-3, -2, -1))
    np.testing.assert_allclose(result.per_step_mse["repeat_last_frame"], repeat, rtol=1e-5)
    np.testing.assert_allclose(
        result.per_step_mse["mean_training_image"], np.mean((scored - 0.25) ** 2, axis=(-3, -2, -1)), rtol=1e-5
    )
    np.testing.assert_allclose(
        result.per_step_mse["autoencoder"], np.mean((0.5 * scored) ** 2, axis=(-3, -2, -1)), rtol=1e-5
    )
    assert result.per_step_mse["prediction"].shape == (5, 4)  # 5 trajectories: chunks of 2, last one padded
    summary = evaluate.summarise(result.per_step_mse["repeat_last_frame"])
    assert summary["mean"] == pytest.approx(1e3 * repeat.mean(axis=1).mean(), rel=1e-5)
    assert summary["std"] == pytest.approx(1e3 * repeat.mean(axis=1).std(), rel=1e-5)
    assert len(summary["per_step_mean"]) == 4 and summary["num_trajectories"] == 5
    np.testing.assert_allclose(summary["per_trajectory"], 1e3 * repeat.mean(axis=1), rtol=1e-5)


def test_the_decoder_at_given_rotations_matches_decoding_them_by_hand():
    spec = model.ModelSpec()
    variables = model.init_variables(spec, key=jax.random.key(0))
    images = _images(num=3)
    rotations = (
        ScipyRotation.random(3 * PROTOCOL.horizon, random_state=1).as_matrix().reshape(3, PROTOCOL.horizon, 3, 3)
    )
    got = evaluate.decoder_mse_at_rotations(spec, variables, images, rotations, PROTOCOL, chunk=2)
    decoded, _ = model.decode(spec, variables, jnp.asarray(rotations.reshape(-1, 3, 3), jnp.float32), train=False)
    scored = images[:, 9:13].astype(np.float64) / 255.0
    want = np.mean((np.asarray(decoded, np.float64).reshape(scored.shape) - scored) ** 2, axis=(-3, -2, -1))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    with pytest.raises(ValueError, match=r"\(N, 4, 3, 3\)"):
        evaluate.decoder_mse_at_rotations(spec, variables, images, rotations[:, :3], PROTOCOL)
    leaky = model.ModelSpec(unpool_with_ground_truth_indices=True)
    with pytest.raises(ValueError, match="pooling indices"):
        evaluate.decoder_mse_at_rotations(leaky, variables, images, rotations, PROTOCOL)


@pytest.mark.parametrize(
    ("dynamics", "leaky"), [("lie_poisson", False), ("lstm", False), ("neural_ode", False), ("lie_poisson", True)]
)
def test_every_method_is_scored_on_the_same_frames(dynamics, leaky):
    spec = model.ModelSpec(dynamics=dynamics, unpool_with_ground_truth_indices=leaky, frame_dt=1.0)
    variables = model.init_variables(spec, key=jax.random.key(0))
    images = _images(num=3)
    result = evaluate.evaluate_split(
        spec, variables, images, np.zeros((28, 28, 3), np.float32), PROTOCOL, show_progress=False
    )
    assert result.per_step_mse["prediction"].shape == (3, 4)
    assert result.encoded_rotations.shape == (3, 13, 3, 3) and result.predicted_rotations.shape == (3, 4, 3, 3)
    # The reference rows do not depend on the method.
    baseline = np.mean((images[:, 9:13] / 255.0 - images[:, 8:9] / 255.0) ** 2, axis=(-3, -2, -1))
    np.testing.assert_allclose(result.per_step_mse["repeat_last_frame"], baseline, rtol=1e-5)
    rotations = result.predicted_rotations.astype(np.float64)
    np.testing.assert_allclose(
        rotations @ np.swapaxes(rotations, -1, -2), np.broadcast_to(np.eye(3), rotations.shape), atol=1e-5
    )


@pytest.mark.parametrize("count", [2, 5])
def test_a_k_frame_initial_state_rolls_a_constant_rate_path_out_exactly(monkeypatch, x64, count):
    # An encoder that returns a path of constant body rate and J = I (Euler's equations keep
    # Omega constant): the rollout from frames F-k .. F-1 must continue the path itself.
    spec = model.ModelSpec(frame_dt=1.0, initial_state_frames=count)
    variables = model.init_variables(spec, key=jax.random.key(0))
    omega, start = np.array([0.05, -0.08, 0.03]), ScipyRotation.random(random_state=count)
    path = np.stack([(start * ScipyRotation.from_rotvec(t * omega)).as_matrix() for t in range(PROTOCOL.num_frames)])
    monkeypatch.setattr(model, "encode_sequence_for_decoding", lambda *args: (jnp.asarray(path), None, None))
    result = evaluate.rollout_trajectory(spec, variables, jnp.zeros((PROTOCOL.num_frames, 28, 28, 3)), PROTOCOL)
    # RK4 at 0.1 rad a step is off ~1e-9 a step; a state one frame off is 0.1 rad off.
    np.testing.assert_allclose(result.predicted_rotations, path[9:], atol=1e-6)
    assert result.predicted_momenta.shape == (PROTOCOL.horizon + count, 3)
    np.testing.assert_allclose(
        result.predicted_momenta, np.broadcast_to(omega, (PROTOCOL.horizon + count, 3)), atol=1e-9
    )
    assert evaluate.conditioning_frames(spec) == count


def test_a_k_frame_initial_state_reads_no_frame_before_its_conditioning_frames(monkeypatch, x64):
    # Frames before F - k may be anything: the rollout does not change.
    spec = model.ModelSpec(frame_dt=1.0, initial_state_frames=4)
    variables = model.init_variables(spec, key=jax.random.key(0))
    rotations = ScipyRotation.random(PROTOCOL.num_frames, random_state=5).as_matrix()
    other = rotations.copy()
    other[:5] = ScipyRotation.random(5, random_state=6).as_matrix()
    outputs = []
    for path in (rotations, other):
        monkeypatch.setattr(
            model, "encode_sequence_for_decoding", lambda *args, path=path: (jnp.asarray(path), None, None)
        )
        frames = jnp.zeros((PROTOCOL.num_frames, 28, 28, 3))
        outputs.append(evaluate.rollout_trajectory(spec, variables, frames, PROTOCOL).predicted_rotations)
    np.testing.assert_array_equal(*outputs)
    other[5] = ScipyRotation.random(random_state=7).as_matrix()
    monkeypatch.setattr(model, "encode_sequence_for_decoding", lambda *args: (jnp.asarray(other), None, None))
    moved = evaluate.rollout_trajectory(spec, variables, frames, PROTOCOL).predicted_rotations
    assert not np.allclose(moved, outputs[0], atol=1e-3)


def test_the_chunked_map_pads_the_last_chunk_and_cuts_the_padding_off():
    shapes = []

    def batched(a, b):
        shapes.append((a.shape, b.shape))
        return {"sum": a + b[:, :1], "first": a[:, 0]}

    a, b = np.arange(10.0).reshape(5, 2), np.arange(15.0).reshape(5, 3)
    out = evaluate.chunked_map(batched, [a, b], 2)
    np.testing.assert_array_equal(out["sum"], a + b[:, :1])
    np.testing.assert_array_equal(out["first"], a[:, 0])
    assert shapes == [((2, 2), (2, 3))] * 3  # one shape: one compile under jax.jit


def test_the_protocol_refuses_trajectories_too_short_or_too_little_conditioning():
    with pytest.raises(ValueError, match="too short to score frames 9..38"):
        evaluate.Protocol().check(num_frames=30, conditioning=2)
    with pytest.raises(ValueError, match="at least the 9 conditioning frames"):
        evaluate.Protocol(first_scored_frame=5).check(num_frames=100, conditioning=9)


@pytest.fixture(scope="module")
def evaluated_workdir(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluated")
    workdir = root / "run"
    run = [
        sys.executable, "-m", "experiments.run", "--config=experiments/configs/test.py", f"--workdir={workdir}",
        f"--config.dataset.path={root / 'data'}",
    ]  # fmt: skip
    subprocess.run(run, cwd=REPO, check=True, capture_output=True)
    # With the rollout's state fitted to the conditioning pixels (one step) from three starts and
    # its encodings checked against J's symmetries: the run's own config says none of it (the
    # flags override it).
    evaluation = subprocess.run(
        [
            sys.executable, "-m", "experiments.evaluate", f"--workdir={workdir}", "--initial_state_fit_steps=1",
            "--initial_state_symmetry_check", "--initial_state_consensus_starts=0.3,0.5",
        ],
        cwd=REPO, check=True, capture_output=True, text=True,
    )  # fmt: skip
    return workdir, evaluation.stdout


def test_eval_json_holds_every_figure_with_its_provenance(evaluated_workdir):
    workdir, stdout = evaluated_workdir
    result = json.loads((workdir / "eval.json").read_text())
    assert {
        "method",
        "dataset",
        "splits",
        "checkpoint",
        "budget",
        "protocol",
        "pixel_mse",
        "latent",
        "latent_val",
        "figures",
        "config",
    } <= set(result)
    assert result["checkpoint"] == {"which": "latest", "step": 8}
    assert result["splits"] == {"train": 7, "val": 1, "test": 2}
    assert result["method"]["dynamics_parameter_count"] == 6 and result["method"]["conditioning_frames"] == 2
    assert result["protocol"]["scored_frames"] == [9, 11]
    for split, count in (("train", 7), ("val", 1), ("test", 2)):
        rows = result["pixel_mse"][split]
        assert set(rows) == {"prediction", "repeat_last_frame", "mean_training_image", "autoencoder"}
        for row in rows.values():
            assert len(row["per_step_mean"]) == 3 and row["num_trajectories"] == count
            assert row["mean"] > 0 and row["std"] >= 0
    inertia = result["latent"]["inertia"]
    assert len(inertia["learned_normalised_moments"]) == 3 and sum(inertia["true_normalised_moments"]) == pytest.approx(
        1
    )
    assert len(inertia["axis_angles_deg"]) == 3
    assert "momentum" in result["latent"] and result["latent"]["true_rad_per_frame"] > 0
    # The residual by how face-on the camera sees the box: bins that cover every test frame.
    by_view = result["latent"]["alignment"]["by_face_on_view"]
    assert len(by_view) == 4 and sum(row["fraction_of_frames"] for row in by_view) == pytest.approx(1)
    assert sum(row["share_of_misses"] for row in by_view) == pytest.approx(
        1 if result["latent"]["alignment"]["fraction_within_0.2_rad"] < 1 else 0
    )
    clear = result["latent"]["speed_clear_of_face_on"]
    assert set(clear) == {"clear_deg", "fraction_of_pairs", "speed_ratio", "median_speed_ratio"}
    assert 0 <= clear["fraction_of_pairs"] <= 1 and clear["median_speed_ratio"] > 0
    turn = result["latent"]["turn_rate"]
    assert turn["spans"] == [1, 5, 10] and len(turn["ratio"]) == 3 and turn["true_max_rad"] > 0
    # The decoder drawing the scored test frames from the aligned true rotations.
    for latent in (result["latent"], result["latent_val"]):
        at_truth = latent["alignment"]["decoder_at_aligned_truth"]
        assert len(at_truth["per_step_mean"]) == 3 and at_truth["mean"] > 0 and at_truth["std"] >= 0
    assert "pose residual" in stdout and "deg from face-on" in stdout and "decoder at the aligned true pose" in stdout
    # The validation split's latent report (what recipes are chosen on) has the same keys.
    assert set(result["latent_val"]) == set(result["latent"])
    assert result["latent_val"]["inertia"]["learned_normalised_moments"] == inertia["learned_normalised_moments"]
    assert (
        "Ours (Lie-Poisson) (state fitted to the conditioning pixels (1 step), encodings turned by J's symmetries "
        "to agree, the fit's starts from the window's consensus at 0.3/0.5 rad too, the lowest pixel cost kept) "
        "at step 8 (latest); 6 dynamics parameters, 2 conditioning frames" in stdout
    )
    # Two encodings always agree with their own line: every consensus start is the window's
    # own, and the tie keeps it.
    assert result["method"]["initial_state_consensus_starts"] == [0.3, 0.5]
    assert result["initial_state_starts"] == {"train": [7, 0, 0], "val": [1, 0, 0], "test": [2, 0, 0]}
    assert (
        "kept a start from the window's consensus at [0.3, 0.5] rad on: train 0 of 7, val 0 of 1, test 0 of 2" in stdout
    )
    assert (
        result["method"]["initial_state_fit_steps"] == 1 and result["config"]["model"]["initial_state_fit_steps"] == 1
    )
    assert result["method"]["initial_state_symmetry_check"] is True
    assert result["method"]["initial_state_fit_rolls"] == 1
    assert result["config"]["model"]["initial_state_symmetry_check"] is True


def test_a_bad_fit_override_is_named_before_the_evaluation_starts(evaluated_workdir):
    workdir, _ = evaluated_workdir
    before = (workdir / "eval.json").read_bytes()
    with pytest.raises(ValueError, match=r"config\.model\.initial_state_fit_steps must be a non-negative integer"):
        report.evaluate_workdir(workdir, initial_state_fit_steps=-3)
    with pytest.raises(ValueError, match=r"config\.model\.initial_state_consensus_starts must be angles in \(0, pi\)"):
        report.evaluate_workdir(workdir, initial_state_consensus_starts=(0.3, 4.0))
    # The run learned its latent end to end: its world frame is its own, not the camera's.
    with pytest.raises(ValueError, match=r"initial_state_fit_rolls=4 .* needs config\.pose_init\.enabled"):
        report.evaluate_workdir(workdir, initial_state_fit_steps=1, initial_state_fit_rolls=4)
    # The run's two-frame window has one pair, the window itself: the command line names it.
    refused = subprocess.run(
        [sys.executable, "-m", "experiments.evaluate", f"--workdir={workdir}", "--initial_state_pair_starts=1"],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip
    assert refused.returncode != 0
    assert "config.model.initial_state_pair_starts=1 needs config.model.initial_state_frames >= 3" in refused.stderr
    assert (workdir / "eval.json").read_bytes() == before


def test_every_figure_is_a_valid_non_empty_image(evaluated_workdir):
    workdir, _ = evaluated_workdir
    written = json.loads((workdir / "eval.json").read_text())["figures"]
    expected = {
        "prediction_strip",
        "rollout_gif",
        "latent_s2s2",
        "horizon_mse",
        "loss_curves",
        "inertia",
        "momentum",
        "energy",
        "principal_axes",
        "residual_by_view",
    }
    assert set(written) == expected
    for name, relative in written.items():
        path = workdir / relative
        assert path.stat().st_size > 0, name
        with Image.open(path) as image:
            image.verify()
        with Image.open(path) as image:
            assert image.format == ("GIF" if name == "rollout_gif" else "PNG") and min(image.size) > 50, name


def test_the_table_prints_the_run_with_reference_rows(evaluated_workdir):
    workdir, _ = evaluated_workdir
    table = subprocess.run(
        [sys.executable, "-m", "experiments.table", f"--workdirs={workdir}"],
        cwd=REPO, check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip
    result = json.loads((workdir / "eval.json").read_text())
    test_row = result["pixel_mse"]["test"]["prediction"]
    assert (
        "| Ours (Lie-Poisson) (state fitted to the conditioning pixels (1 step), encodings turned by J's symmetries "
        "to agree, the fit's starts from the window's consensus at 0.3/0.5 rad too, the lowest pixel cost kept) | "
        in table
    )
    assert f"{test_row['mean']:.2f} ± {test_row['std']:.2f}" in table
    assert "repeat last conditioning frame (reference)" in table and "mean training image (reference)" in table
    assert "Ablation" in table and "Latent space" in table
    pose = result["latent"]["alignment"]
    assert (
        f"| {pose['residual_rad']:.3f}, {pose['residual_median_rad']:.3f} | {pose['fraction_within_0.2_rad']:.1%} ("
        in table
    )
    repeat_gap = np.mean(
        np.asarray(result["pixel_mse"]["test"]["repeat_last_frame"]["per_trajectory"])
        - np.asarray(test_row["per_trajectory"])
    )
    assert "Paired differences" in table and f"| {repeat_gap:+.2f} |" in table
    val_table = subprocess.run(
        [sys.executable, "-m", "experiments.table", "--split=val", f"--workdirs={workdir}"],
        cwd=REPO, check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip
    val_row = result["pixel_mse"]["val"]["prediction"]
    assert "| Val | AE floor (val) |" in val_table and f"{val_row['mean']:.2f} ± {val_row['std']:.2f}" in val_table


def _table_result(workdir, label, prediction, repeat, preset="uniform_prism"):
    def row(values):
        return {"mean": float(np.mean(values)), "std": float(np.std(values)), "per_trajectory": list(values)}

    return {
        "workdir": workdir,
        "dataset": {"preset": preset, "num_trajectories": 1000},
        "method": {"label": label, "leaky_decoder": False},
        "pixel_mse": {
            "test": {
                "prediction": row(prediction), "repeat_last_frame": row(repeat),
                "mean_training_image": row(np.full_like(repeat, 60.0)),
            }
        },
    }  # fmt: skip


def test_the_paired_table_matches_scipys_paired_t_test_and_refuses_unpaired_runs():
    from scipy import stats

    from experiments import table

    rng = np.random.default_rng(3)
    repeat = rng.uniform(40, 90, size=50)
    model_errors = rng.uniform(20, 80, size=50)
    baseline_errors = model_errors + rng.normal(1.5, 4.0, size=50)  # correlated with the model's
    results = [
        _table_result("runs/m", "Ours", model_errors, repeat),
        _table_result("runs/b", "LSTM", baseline_errors, repeat),
    ]
    text = table.paired_table(results)
    difference = baseline_errors - model_errors
    t = stats.ttest_rel(baseline_errors, model_errors).statistic
    line = next(line for line in text.splitlines() if "| LSTM |" in line)
    assert f"| {difference.mean():+.2f} | {difference.mean() / t:.2f} | {int((difference > 0).sum())} of 50 |" in line
    assert f"| {np.mean(repeat - model_errors):+.2f} |" in text  # the reference rows are paired too
    # Another split (other trajectories) or an old eval.json cannot be paired.
    shuffled = _table_result("runs/x", "LSTM", baseline_errors, repeat[::-1])
    with pytest.raises(ValueError, match="runs/x and runs/m scored different test trajectories"):
        table.paired_table([results[0], shuffled])
    del results[1]["pixel_mse"]["test"]["prediction"]["per_trajectory"]
    with pytest.raises(ValueError, match="runs/b/eval.json has no per-trajectory test errors"):
        table.paired_table(results)


@pytest.mark.parametrize(
    "errors, expected",
    [([1, 5, 1, 1], 3), ([1, 1, 1, 1], 1), ([3, 3, 3, 1], 4), ([1, 1, 1, 3], None), ([3, 1, 3, 1], 4)],
)
def test_below_from_is_the_first_step_that_stays_below_to_the_end(errors, expected):
    from experiments import table

    assert table.below_from(errors, [2, 2, 2, 2]) == expected


def test_the_targets_table_states_each_target_of_a_run():
    from experiments import table

    result = _table_result("runs/m", "Ours", np.array([30.0, 50.0]), np.array([80.0, 120.0]))
    result["pixel_mse"]["test"]["prediction"]["per_step_mean"] = [20.0, 30.0, 10.0, 40.0]
    result["pixel_mse"]["test"]["repeat_last_frame"]["per_step_mean"] = [5.0, 25.0, 50.0, 60.0]
    result["latent"] = {
        "encoded_rad_per_frame": 0.075, "true_rad_per_frame": 0.068, "alignment": {"residual_rad": 1.86},
        "inertia": {"max_relative_error": 0.46},
    }  # fmt: skip
    line = table.targets_table([result]).splitlines()[-1]
    assert line == "| uniform_prism (1000 traj.) | Ours | 0.40 | 3 | 1.10 | 46% | 1.86 |"


def test_evaluating_a_directory_without_a_run_names_what_is_missing(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "experiments.evaluate", f"--workdir={tmp_path}"],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip
    assert result.returncode != 0 and "config.json not found" in result.stderr


def test_splits_sharing_one_compiled_function_score_as_each_alone():
    spec = model.ModelSpec()
    variables = model.init_variables(spec, key=jax.random.key(2))
    shared = evaluate.split_function(spec, PROTOCOL)
    for seed, num in ((0, 3), (1, 2)):  # two splits of different sizes through one function
        images, mean_image = _images(num=num, seed=seed), np.full((28, 28, 3), 0.5, np.float32)
        alone = evaluate.evaluate_split(spec, variables, images, mean_image, PROTOCOL, chunk=2, show_progress=False)
        got = evaluate.evaluate_split(
            spec, variables, images, mean_image, PROTOCOL, chunk=2, show_progress=False, batched=shared
        )
        for name, errors in alone.per_step_mse.items():
            np.testing.assert_array_equal(got.per_step_mse[name], errors, err_msg=name)
        np.testing.assert_array_equal(got.predicted_rotations, alone.predicted_rotations)
        np.testing.assert_array_equal(got.chosen_starts, np.zeros(num, np.int32))
    assert shared._cache_size() == 1  # one compile for both


def test_a_context_encoder_blind_to_its_context_rolls_out_as_the_one_frame_model():
    from tests.test_model import _blind_to_context

    one, spec = model.ModelSpec(), model.ModelSpec(encoder_context=4)
    one_frame = model.init_variables(one, key=jax.random.key(0))
    variables = _blind_to_context(spec, one_frame)
    images = _images(num=2, frames=13)
    got = evaluate.evaluate_split(
        spec, variables, images, np.zeros((28, 28, 3)), PROTOCOL, chunk=2, show_progress=False
    )
    want = evaluate.evaluate_split(
        one, one_frame, images, np.zeros((28, 28, 3)), PROTOCOL, chunk=2, show_progress=False
    )
    assert got.encoded_rotations.shape == (2, 13 - 3, 3, 3)  # frames 3 .. 12
    np.testing.assert_allclose(got.encoded_rotations, want.encoded_rotations[:, 3:], atol=2e-5)
    for name, errors in want.per_step_mse.items():
        np.testing.assert_allclose(got.per_step_mse[name], errors, rtol=1e-4, atol=1e-7, err_msg=name)
    np.testing.assert_allclose(got.predicted_momenta, want.predicted_momenta, rtol=1e-4, atol=1e-5)
    recon = evaluate.reconstruction_report(spec, variables, images, np.zeros((28, 28, 3)))
    assert recon["num_frames"] == 2 * (13 - 3)
    # The one-frame floor over frames 3 .. 12 only.
    expected = evaluate.reconstruction_report(one, one_frame, images[:, 3:], np.zeros((28, 28, 3)))
    np.testing.assert_allclose(recon["reconstruction_mse"], expected["reconstruction_mse"], rtol=1e-4)
    # The rollout from frames 7 and 8 may read frames 5 .. 8 and none from the first scored one on.
    with pytest.raises(ValueError, match="at least the 10 conditioning frames"):
        evaluate.evaluate_split(model.ModelSpec(encoder_context=9), None, images, None, PROTOCOL)


@pytest.mark.parametrize("context", [1, 4])
def test_latent_report_of_a_perfect_latent_in_another_frame_and_scale_matches_the_truth(x64, context):
    # A latent that is the truth seen through constant rotations C (world) and B (body),
    # with J learned as 3 B J B^T and time in frames: after alignment every figure must
    # agree with the simulation (the units, the frame changes and the scale are right).
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation as ScipyRotation

    from so3jax import dynamics, inertia, so3

    dt, protocol = 1e-3, evaluate.Protocol(first_scored_frame=9, horizon=6)
    inverse_inertia = np.array([[2.4, 0.1, 0.0], [0.1, 0.71, 0.05], [0.0, 0.05, 0.6]])
    rng = np.random.default_rng(0)
    rotations, momenta = [], []
    for q0 in ScipyRotation.random(4, random_state=1).as_quat(scalar_first=True):
        pi0 = rng.normal(size=3)
        states = dynamics.rollout(
            q0, 50 * pi0 / np.linalg.norm(pi0), inverse_inertia, dt, 14, solver="tsit5", rtol=1e-12, atol=1e-12
        )
        rotations.append(np.asarray(so3.quaternion_to_rotation(states.q)))
        momenta.append(np.asarray(states.pi))
    rotations, momenta = np.stack(rotations), np.stack(momenta)
    dataset = SimpleNamespace(
        rotations=rotations, angular_momentum=momenta, inverse_inertia=inverse_inertia, metadata={"dt": dt}
    )
    world, body = ScipyRotation.random(2, random_state=2).as_matrix()
    learned = 3.0 * body @ np.linalg.inv(inverse_inertia) @ body.T
    variables = {"params": {"inertia": inertia.params_from_spd(jnp.asarray(learned))}}
    turn_angles = 0.01 * np.arange(1, 7)
    turns = ScipyRotation.from_rotvec(turn_angles[:, None] * np.array([0.6, 0.0, 0.8])).as_matrix()
    result = evaluate.SplitEvaluation(
        per_step_mse={},
        encoded_rotations=(world @ rotations @ body.T)[:, context - 1 :],  # a context encoder's frames c ..
        # The scored frames' truth in the latent's frames, turned by 0.01, 0.02, .. rad about a fixed axis.
        predicted_rotations=world @ rotations[:, 9:] @ body.T @ turns,
        predicted_momenta=3.0 * dt * momenta[:, 7:] @ body.T,  # J_l Omega per frame = 3 dt B pi
    )
    latent, curves = report.latent_report(
        model.ModelSpec(frame_dt=1.0, encoder_context=context), variables, dataset, np.arange(4), result, protocol
    )
    assert latent["alignment"]["residual_rad"] < 1e-6
    np.testing.assert_allclose(latent["alignment"]["body_rotation"], body, atol=1e-6)
    assert latent["inertia"]["max_relative_error"] < 1e-6 and max(latent["inertia"]["axis_angles_deg"]) < 1e-3
    assert latent["speed_ratio"] == pytest.approx(1.0, abs=1e-9)
    assert latent["turn_rate"]["rate_ratio"] == pytest.approx(1.0, abs=1e-9)
    assert latent["momentum"]["predicted_relative_rms_error"] < 1e-6
    np.testing.assert_allclose(latent["alignment"]["rollout_angle_rad"]["per_step_mean"], turn_angles, atol=1e-9)
    assert latent["alignment"]["rollout_angle_rad"]["mean"] == pytest.approx(0.035, abs=1e-9)
    # Two-frame rates are midpoint estimates: O(dt^2) from the mean of the end points.
    assert latent["momentum"]["encoded_relative_rms_error"] < 2e-3
    assert latent["momentum"]["encoded_energy_relative_std"] < 2e-3
    np.testing.assert_allclose(curves["predicted_momenta"][7:], momenta[0, 7:], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(curves["predicted_energy"][7:], curves["true_energy"][7:], rtol=1e-6)
    # The truth in the latent's frames, on frames 0 .. F+H-1 whatever the context.
    np.testing.assert_allclose(curves["aligned_true_rotations"], world @ rotations[0] @ body.T, atol=1e-6)
    assert np.all(np.isnan(curves["encoded_momenta"][:context]))  # no encoded rate before frame c
    np.testing.assert_allclose(curves["encoded_momenta"][context:-1], momenta[0, context:-1], atol=1e-2)  # |pi| = 50


def test_a_run_s_label_names_each_departure_from_the_paper():
    from experiments.configs import default

    config = default.get_config()
    assert report.method_label(model.ModelSpec(), config) == "Ours (Lie-Poisson)"
    config.model.decoder_kind = "ray"
    config.loss_weights.energy = 0.0
    config.recipe.seq_len_curriculum = "0:5,100:10"
    label = report.method_label(model.ModelSpec(decoder_kind="ray"), config)
    assert label == "Ours (Lie-Poisson) (ray decoder, latent weights 1/1/0, window curriculum 0:5,100:10)"
    label = report.method_label(model.ModelSpec(encoder_context=5, initial_state_frames=5), default.get_config())
    assert label == "Ours (Lie-Poisson) (5-frame encoder, 5-frame initial state)"
    label = report.method_label(model.ModelSpec(encoder_context=5), default.get_config(), refit_steps=3000)
    assert label == "Ours (Lie-Poisson) (5-frame encoder, decoder refit 3000 steps)"
    label = report.method_label(
        model.ModelSpec(decoder_input_octaves=4, decoder_hidden=(256, 512)), default.get_config()
    )
    assert label == "Ours (Lie-Poisson) (decoder input octaves 4, decoder hidden 256/512)"
    label = report.method_label(
        model.ModelSpec(encoder_context=5, initial_state_frames=5, initial_state_fit_steps=5), default.get_config()
    )
    assert label == (
        "Ours (Lie-Poisson) (5-frame encoder, 5-frame initial state, state fitted to the conditioning pixels (5 steps))"
    )


def _old_workdir(tmp_path, **removed):
    # An older run's config.json: today's fields plus options that have since been removed.
    from experiments.configs import test as test_config

    stored = json.loads(test_config.get_config().to_json_best_effort())
    for name, value in removed.items():
        section, field = name.split(".")
        stored[section][field] = value
    (tmp_path / "config.json").write_text(json.dumps(stored))
    return tmp_path


def test_removed_options_at_their_old_defaults_are_dropped_with_a_note(tmp_path, caplog):
    workdir = _old_workdir(tmp_path, **report.REMOVED_OPTIONS)
    with caplog.at_level("WARNING"):
        config = report.load_config(workdir)
    for name in report.REMOVED_OPTIONS:
        section, field = name.split(".")
        assert field not in config[section], name
        assert name in caplog.text
    assert "ignoring removed option" in caplog.text
    assert config.training.num_steps == json.loads((workdir / "config.json").read_text())["training"]["num_steps"]


@pytest.mark.parametrize("name", sorted(report.REMOVED_OPTIONS))
def test_a_run_trained_with_a_removed_option_is_refused_by_name(tmp_path, name):
    workdir = _old_workdir(tmp_path, **{name: not report.REMOVED_OPTIONS[name]})
    with pytest.raises(ValueError, match=f"config.json: {name}=.* removed"):
        report.load_config(workdir)


def test_a_run_of_the_removed_upsample_decoder_is_refused(tmp_path):
    workdir = _old_workdir(tmp_path, **{"model.decoder_kind": "upsample"})
    with pytest.raises(ValueError, match="model.decoder_kind='upsample' was removed"):
        report.load_config(workdir)


@pytest.mark.parametrize("command", ["evaluate", "run"])
def test_evaluating_or_resuming_such_a_run_exits_with_the_message_and_no_traceback(tmp_path, command):
    workdir = _old_workdir(tmp_path, **{"recipe.relative_latent_terms": True})
    arguments = [f"--workdir={workdir}"] + (["--config=experiments/configs/test.py"] if command == "run" else [])
    result = subprocess.run(
        [sys.executable, "-m", f"experiments.{command}", *arguments], cwd=REPO, capture_output=True, text=True
    )
    assert result.returncode != 0
    assert "recipe.relative_latent_terms=True is an option that was removed" in result.stderr
    assert "Traceback" not in result.stderr
    assert sorted(path.name for path in workdir.iterdir()) == ["config.json"]  # nothing was started


def test_within_beyond_weights_the_bins_past_the_angle_by_their_frames():
    from experiments import table

    def row(low, high, fraction, within):
        return {"face_on_deg": [low, high], "fraction_of_frames": fraction, "mean_rad": 0.1,
                "fraction_within_0.2_rad": within}  # fmt: skip

    bins = [row(0, 10, 0.1, 0.0), row(10, 20, 0.2, 0.5), row(20, 30, 0.3, 0.9), row(30, 55, 0.4, 1.0)]
    assert table.within_beyond(bins, 20.0) == pytest.approx((0.3 * 0.9 + 0.4 * 1.0) / 0.7)
    assert table.within_beyond(bins, 0.0) == pytest.approx(0.1 * 0.0 + 0.2 * 0.5 + 0.3 * 0.9 + 0.4)
    assert table.within_beyond(None, 20.0) is None  # an eval.json from before the bins


def test_the_rollout_from_the_aligned_true_state_with_the_true_j_is_the_aligned_truth(evaluated_workdir):
    # The two-sided alignment maps the true path into the latent (C R B^T) and Euler's
    # equations with it (J -> B J B^T), whatever the untrained model's C, B and J: so the
    # true-J row retraces the truth and decodes as the decoder at the aligned truth does.
    workdir, _ = evaluated_workdir
    result = json.loads((workdir / "eval.json").read_text())
    run = report.load_run(workdir)
    spec, variables, dataset, protocol, index = run.spec, run.variables, run.dataset, run.protocol, run.splits["test"]
    rows = report.rollouts_from_aligned_truth(
        spec, variables, dataset, index, result["latent"]["alignment"], protocol, fit_steps=1
    )
    assert tuple(rows) == report.ORACLE_ROWS
    # The state is the true one (the rotation and the dataset's momentum), so the true-J row
    # is off the truth by RK4's and float32's error alone (~1e-4 rad over the window).
    true_j, learned_j = (
        rows["truth, true J"]["angle_rad_per_step_mean"],
        rows["truth, learned J"]["angle_rad_per_step_mean"],
    )
    assert max(true_j) < 1e-3 and learned_j[-1] > 2 * true_j[-1]  # the untrained J turns the path away
    at_truth = result["latent"]["alignment"]["decoder_at_aligned_truth"]["mean"]
    assert rows["truth, true J"]["mean"] == pytest.approx(at_truth, rel=0.02)
