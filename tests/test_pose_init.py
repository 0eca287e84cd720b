"""so3jax.pose_init: the physical projection of J, and a pose-first run end to end with its caches."""

import dataclasses
import json
import logging
import shutil

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as ScipyRotation

from experiments import table
from experiments.configs import test as test_config
from so3jax import decoder_refit, inertia, model, pose_init, pose_search, train, trajectory_fit
from so3jax import report as report_module

TINY_POSE_INIT = dict(
    enabled=True, search_trajectories=2, grid_size=256, num_neighbours=8, num_splats=16, search_rounds=2,
    refine_steps=50, amortise_steps=4, amortise_encoder_steps=2, amortise_batch=4, search_restarts=1,
)  # fmt: skip


def test_physical_inertia_keeps_a_physical_j_and_mends_a_degenerate_one():
    axes = ScipyRotation.random(random_state=0).as_matrix()
    physical = axes @ np.diag([0.2, 0.35, 0.45]) @ axes.T
    np.testing.assert_allclose(pose_init.physical_inertia(physical), physical, atol=1e-12)
    mended = pose_init.physical_inertia(axes @ np.diag([1e-4, 0.3, 0.7]) @ axes.T)
    moments, mended_axes = np.linalg.eigh(mended)
    assert np.isclose(moments.sum(), 1.0)
    assert moments[0] > 0.015  # raised to about the floor, 2 % of the trace
    assert moments[2] <= moments[0] + moments[1] + 1e-12  # triangle inequality
    np.testing.assert_allclose(np.abs(mended_axes.T @ axes), np.eye(3), atol=1e-9)  # the same axes


@pytest.fixture(scope="module")
def pose_first_run(tiny_dataset, tmp_path_factory):
    """A tiny pose-first run of 4 steps: ``(config, workdir, final state)``, shared by the tests below."""
    config = test_config.get_config()
    with config.unlocked():
        config.dataset.path = str(tiny_dataset)
        config.model.time_unit = "frames"
        config.training.num_steps = 4
        config.pose_init.update(TINY_POSE_INIT)
    workdir = tmp_path_factory.mktemp("pose_first") / "run"
    state = train.train_and_evaluate(config, workdir)
    return config, workdir, state


def test_a_pose_first_run_starts_from_its_stages_and_reuses_them_on_resume(pose_first_run, monkeypatch):
    config, workdir, state = pose_first_run
    config = config.copy_and_resolve_references()
    cache = workdir / train.POSE_INIT_DIR
    report = json.loads((cache / "report.json").read_text())
    assert set(report) == {"search", "refine", "label", "amortise"}
    assert report["label"]["trajectories"] == 7  # every training trajectory of the 10 (test 0.2, val 0.1)
    assert report["amortise"]["settings"]["amortise_encoder_steps"] == 2
    with np.load(cache / "label.npz") as labels:
        rotations = labels["rotations"]
    assert rotations.shape == (7, 12, 3, 3)
    np.testing.assert_allclose(
        np.swapaxes(rotations, -1, -2) @ rotations, np.broadcast_to(np.eye(3), rotations.shape), atol=1e-4
    )
    # The model starts from the fitted J, made physical and scaled to unit trace.
    with np.load(cache / "refine.npz") as refined:
        expected = pose_init.physical_inertia(refined["inertia"])
    stored = flax.serialization.msgpack_restore((cache / "amortised.msgpack").read_bytes())
    start = np.asarray(inertia.spd_from_params(stored["params"]["inertia"]))
    np.testing.assert_allclose(start, expected, atol=1e-5)
    # config.pose_init.hold_inertia: the fine-tuning's four steps left J where it started.
    assert config.pose_init.hold_inertia
    held = np.asarray(inertia.spd_from_params(jax.device_get(state.params["inertia"])))
    np.testing.assert_allclose(held, start, atol=1e-7)
    # A rerun resumes its checkpoints and runs no stage again (the search would raise).
    monkeypatch.setattr(pose_search, "discover_poses", lambda *a, **k: pytest.fail("the search ran again"))
    with config.unlocked():
        config.training.num_steps = 6
    state = train.train_and_evaluate(config, workdir)
    assert int(jax.device_get(state.step)) == 6


def test_a_pose_first_run_evaluates_with_the_rolls(pose_first_run):
    # The evaluation's whole path with both (their mathematics: tests/test_state_fit.py).
    config, workdir, _ = pose_first_run
    (workdir / "config.json").write_text(config.to_json_best_effort(indent=2) + "\n")  # as experiments.run does
    result = report_module.evaluate_workdir(
        workdir, show_progress=False, initial_state_fit_steps=1, initial_state_fit_rolls=4, score_train=False
    )
    assert result["method"]["initial_state_fit_rolls"] == 4
    assert "the kept start refitted with the frames' 4 quarter-turn rolls" in result["method"]["label"]
    assert all(np.isfinite(row["mean"]) for rows in result["pixel_mse"].values() for row in rows.values())
    # Without the training split (score_train=False): its rows and its seconds are absent, and
    # the table prints a dash in its column.
    assert set(result["pixel_mse"]) == {"val", "test"} and set(result["initial_state_starts"]) == {"val", "test"}
    assert set(result["protocol"]["seconds_per_split"]) == {"val", "test"}
    result["workdir"] = str(workdir)
    row = next(line for line in table.table_1([result]).splitlines() if "Ours" in line)
    assert row.split(" | ")[2] == "–"


def test_stage_settings_carry_every_earlier_stage_and_the_frames():
    images = np.zeros((3, 4, 8, 8, 3), np.uint8)
    base = pose_init.stage_settings(pose_init.PoseInitSpec(), images)
    changed = pose_init.stage_settings(pose_init.PoseInitSpec(refine_steps=7), images)
    assert changed["search"] == base["search"]
    assert all(changed[stage] != base[stage] for stage in ("refine", "label", "amortise"))
    assert pose_init._changed_fields(base["amortise"], changed["amortise"]) == ["refine_steps"]
    other_frames = images.copy()
    other_frames[1, 0, 2, 2, 0] = 1
    moved = pose_init.stage_settings(pose_init.PoseInitSpec(), other_frames)
    assert pose_init._changed_fields(base["search"], moved["search"]) == ["data"]


def test_a_changed_setting_recomputes_its_stage_and_every_later_one(pose_first_run, tmp_path, monkeypatch, caplog):
    config, first, _ = pose_first_run
    config = config.copy_and_resolve_references()
    before = json.loads((first / train.POSE_INIT_DIR / "report.json").read_text())
    second = tmp_path / "second"
    shutil.copytree(first / train.POSE_INIT_DIR, second / train.POSE_INIT_DIR)
    with config.unlocked():
        config.pose_init.refine_steps = 51
        config.training.num_steps = 1
    monkeypatch.setattr(pose_search, "discover_poses", lambda *a, **k: pytest.fail("the search ran again"))
    with caplog.at_level(logging.WARNING):
        train.train_and_evaluate(config, second)
    assert "refine in" in caplog.text and "other settings (refine_steps)" in caplog.text
    after = json.loads((second / train.POSE_INIT_DIR / "report.json").read_text())
    assert after["search"] == before["search"]  # reused
    for stage in ("refine", "label", "amortise"):
        assert after[stage]["settings"]["refine_steps"] == 51, stage


def test_hold_encoder_leaves_the_amortised_encoder_and_trains_the_decoder(pose_first_run, tmp_path):
    config, first, _ = pose_first_run
    config = config.copy_and_resolve_references()
    second = tmp_path / "held"
    shutil.copytree(first / train.POSE_INIT_DIR, second / train.POSE_INIT_DIR)
    with config.unlocked():
        config.pose_init.hold_encoder = True
        config.training.num_steps = 3
    state = train.train_and_evaluate(config, second)
    stored = flax.serialization.msgpack_restore((second / train.POSE_INIT_DIR / "amortised.msgpack").read_bytes())
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)), stored["params"]["encoder"],
                        jax.device_get(state.params["encoder"]))  # fmt: skip
    assert all(jax.tree.leaves(same))
    moved = jax.tree.map(lambda a, b: np.abs(np.asarray(a) - np.asarray(b)).max(), stored["params"]["decoder"],
                         jax.device_get(state.params["decoder"]))  # fmt: skip
    assert max(jax.tree.leaves(moved)) > 0


def test_a_context_encoder_s_amortise_batch_stacks_each_frame_after_the_ones_before_it():
    model_spec = model.ModelSpec(encoder_context=3)
    variables = jax.jit(lambda key: model.init_variables(model_spec, key=key))(jax.random.key(0))
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 5, 28, 28, 3), dtype=np.uint8)
    targets = ScipyRotation.random(10, random_state=1).as_matrix().astype(np.float32).reshape(2, 5, 3, 3)
    spec = pose_init.PoseInitSpec(amortise_steps=1, amortise_batch=64)
    built = pose_init.make_amortise_step(spec, model_spec, variables, frames, targets)
    batch = jax.device_get(built.sample(jax.random.key(3)))
    assert batch.encoder_images.shape == (64, 28, 28, 9)
    drawn = set()
    for image, rotation, stack in zip(batch.images, batch.rotations, batch.encoder_images, strict=True):
        distance = np.abs(frames / 255.0 - image).sum(axis=(2, 3, 4))
        trajectory, step = np.unravel_index(np.argmin(distance), distance.shape)
        drawn.add((int(trajectory), int(step)))
        np.testing.assert_array_equal(rotation, targets[trajectory, step])
        expected = np.concatenate(
            [frames[trajectory, step - 2], frames[trajectory, step - 1], frames[trajectory, step]], -1
        )
        np.testing.assert_allclose(stack, expected / 255.0, atol=1e-7)
    # Only frames with two before them are drawn; 64 draws from 6 frames reach them all.
    assert drawn == {(i, t) for i in range(2) for t in range(2, 5)}
    with pytest.raises(ValueError, match="trajectories of more than 2 frames"):
        pose_init.make_amortise_step(spec, model_spec, variables, frames[:, :2], targets[:, :2])


def test_the_amortise_step_is_the_chordal_regression_plus_the_decoder_mse_under_adam():
    model_spec = model.ModelSpec()
    variables = jax.jit(lambda key: model.init_variables(model_spec, key=key))(jax.random.key(0))
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (6, 28, 28, 3), dtype=np.uint8)
    targets = ScipyRotation.random(6, random_state=1).as_matrix().astype(np.float32)
    spec = pose_init.PoseInitSpec(amortise_steps=1, amortise_batch=4, amortise_learning_rate=1e-3)
    key = jax.random.key(3)
    built = pose_init.make_amortise_step(spec, model_spec, variables, frames[None], targets[None])
    batch = jax.device_get(built.sample(jax.random.fold_in(key, 0)))  # the batch of amortise's step 0
    for image, rotation in zip(batch.images, batch.rotations, strict=True):  # each frame with its own rotation
        drawn = int(np.argmin(np.abs(frames / 255.0 - image).sum(axis=(1, 2, 3))))
        np.testing.assert_allclose(image, frames[drawn] / 255.0, atol=1e-7)
        np.testing.assert_array_equal(rotation, targets[drawn])
    params, batch_stats, _ = built.start(variables)
    loss, (_, angle, mse) = jax.jit(built.loss)(params, batch_stats, batch)

    # The reference: the encoder's angle to each target from scipy, its chord 2 sqrt(2) sin(theta / 2), the MSE.
    (encoded, encoder_stats), (decoded, decoder_stats) = jax.jit(
        lambda images, rotations: (
            model.encode(model_spec, variables, images, train=True),
            model.decode(model_spec, variables, rotations, train=True),
        )
    )(batch.encoder_images, batch.rotations)
    theta = (
        ScipyRotation.from_matrix(np.asarray(encoded, np.float64)).inv()
        * ScipyRotation.from_matrix(np.asarray(batch.encoder_rotations, np.float64))
    ).magnitude()
    expected_mse = np.mean((np.asarray(decoded, np.float64) - batch.images) ** 2)
    np.testing.assert_allclose(loss, np.mean(2 * np.sqrt(2) * np.sin(theta / 2)) + expected_mse, rtol=1e-5)
    np.testing.assert_allclose(angle, theta.mean(), atol=1e-4)
    np.testing.assert_allclose(mse, expected_mse, rtol=1e-5)

    # amortise's one step is Adam's first, at the peak rate: -lr g / (|g| + eps).
    trained, figures = pose_init.amortise(
        spec, model_spec, variables, frames[None], targets[None], key=key, show_progress=False
    )
    np.testing.assert_allclose(figures["rotation_loss_rad"], theta.mean(), atol=1e-4)

    def reference_loss(networks):
        full = {"params": {**variables["params"], **networks}, "batch_stats": variables["batch_stats"]}
        rotations, _ = model.encode(model_spec, full, batch.encoder_images, train=True)
        images, _ = model.decode(model_spec, full, batch.rotations, train=True)
        chords = jnp.linalg.norm((rotations - batch.encoder_rotations).reshape(-1, 9), axis=-1)
        return jnp.mean(chords) + jnp.mean((images - batch.images) ** 2)

    grads = jax.jit(jax.grad(reference_loss))(params)
    for name in ("encoder", "decoder"):
        for moved, start, grad in zip(
            jax.tree.leaves(trained["params"][name]),
            jax.tree.leaves(params[name]),
            jax.tree.leaves(grads[name]),
            strict=True,
        ):
            grad = np.asarray(grad, np.float64)
            clear = np.abs(grad) > 1e-5  # well above float32 rounding of g, where -lr g / (|g| + eps) is stable
            step = np.asarray(moved, np.float64) - np.asarray(start, np.float64)
            np.testing.assert_allclose(step[clear], -1e-3 * grad[clear] / (np.abs(grad[clear]) + 1e-8), rtol=2e-4)
            assert np.all(np.abs(step) <= 1e-3 + 1e-6)  # Adam's first step is at most lr (float32 rounding aside)
    np.testing.assert_array_equal(
        np.asarray(trained["params"]["inertia"]), np.asarray(variables["params"]["inertia"])
    )  # J is not the stage's to train
    # The batch statistics are the batch's, as the networks' train mode leaves them.
    jax.tree.map(
        lambda got, want: np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7),
        jax.device_get(trained["batch_stats"]),
        jax.device_get({"encoder": encoder_stats, "decoder": decoder_stats}),
    )


def test_the_encoder_alone_phase_regresses_the_encoder_and_leaves_the_decoder_as_the_joint_phase_left_it():
    model_spec = model.ModelSpec()
    variables = jax.jit(lambda key: model.init_variables(model_spec, key=key))(jax.random.key(0))
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (1, 6, 28, 28, 3), dtype=np.uint8)
    targets = ScipyRotation.random(6, random_state=1).as_matrix().astype(np.float32)[None]
    key = jax.random.key(3)
    joint = pose_init.PoseInitSpec(amortise_steps=1, amortise_batch=4)
    phased = pose_init.PoseInitSpec(amortise_steps=1, amortise_encoder_steps=1, amortise_batch=4)
    after_joint, joint_figures = pose_init.amortise(
        joint, model_spec, variables, frames, targets, key=key, show_progress=False
    )
    trained, figures = pose_init.amortise(phased, model_spec, variables, frames, targets, key=key, show_progress=False)
    assert "reconstruction_mse" in figures and figures["reconstruction_mse"] == joint_figures["reconstruction_mse"]
    for tree in ("params", "batch_stats"):
        same = jax.tree.map(np.array_equal, jax.device_get(trained[tree]["decoder"]),
                            jax.device_get(after_joint[tree]["decoder"]))  # fmt: skip
        assert all(jax.tree.leaves(same)), tree

    # The encoder's second step is Adam's second on the regression term alone, at the
    # encoder's cosine over both phases: lr(1) = lr0 (0.01 + 0.99 (1 + cos(pi / 2)) / 2).
    built = pose_init.make_amortise_step(phased, model_spec, variables, frames, targets)
    first = built.sample(jax.random.fold_in(key, 0))
    second = jax.device_get(built.sample(jax.random.fold_in(key, 1)))

    def regression(encoder, batch, stats):
        full = {"params": {**variables["params"], "encoder": encoder}, "batch_stats": stats}
        rotations, _ = model.encode(model_spec, full, batch.encoder_images, train=True)
        return jnp.mean(jnp.linalg.norm((rotations - batch.encoder_rotations).reshape(-1, 9), axis=-1))

    def full_loss(encoder):  # the joint phase's loss, as the encoder sees it
        full = {"params": {**variables["params"], "encoder": encoder}, "batch_stats": variables["batch_stats"]}
        images, _ = model.decode(model_spec, full, first.rotations, train=True)
        return regression(encoder, first, variables["batch_stats"]) + jnp.mean((images - first.images) ** 2)

    start = jax.device_get(variables["params"]["encoder"])
    g1 = jax.device_get(jax.jit(jax.grad(full_loss))(start))
    after_first = jax.device_get(after_joint["params"]["encoder"])
    g2 = jax.device_get(jax.jit(jax.grad(regression))(after_first, second, after_joint["batch_stats"]))
    rate = 1e-3 * (0.01 + 0.99 * 0.5 * (1 + np.cos(np.pi / 2)))
    for moved, before, a, b in zip(*(jax.tree.leaves(t) for t in (trained["params"]["encoder"], after_first, g1, g2)),
                                   strict=True):  # fmt: skip
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        m = 0.1 * 0.9 * a + 0.1 * b  # Adam's moments after two steps, bias-corrected below
        v = 0.001 * 0.999 * a**2 + 0.001 * b**2
        expected = -rate * (m / (1 - 0.9**2)) / (np.sqrt(v / (1 - 0.999**2)) + 1e-8)
        clear = (np.abs(a) > 1e-5) & (np.abs(b) > 1e-5)
        step = np.asarray(moved, np.float64) - np.asarray(before, np.float64)
        # Where the two gradients nearly cancel, m is a small difference of them, and the float32
        # rounding of g1 and g2 (computed by other programs than the step's) moves it by up to a
        # thousandth of the step size (8.9e-4 of it seen on a CPU with AVX-512); a wrong moment,
        # bias correction or rate moves a step by a sizeable part of it.
        np.testing.assert_allclose(step[clear], expected[clear], rtol=2e-3, atol=2e-3 * rate)


def test_the_encoder_alone_phase_is_recorded_in_the_amortise_settings_only_when_set():
    images = np.zeros((3, 4, 8, 8, 3), np.uint8)
    base = pose_init.stage_settings(pose_init.PoseInitSpec(), images)
    assert "amortise_encoder_steps" not in base["amortise"]  # caches made before the phase existed still match
    phased = pose_init.stage_settings(pose_init.PoseInitSpec(amortise_encoder_steps=5), images)
    assert pose_init._changed_fields(base["amortise"], phased["amortise"]) == ["amortise_encoder_steps"]
    assert phased["label"] == base["label"]


def test_a_negative_encoder_phase_is_named_before_work_starts(tiny_dataset):
    config = test_config.get_config()
    with config.unlocked():
        config.dataset.path = str(tiny_dataset)
        config.pose_init.update(TINY_POSE_INIT)
        config.pose_init.amortise_encoder_steps = -1
    with pytest.raises(ValueError, match="config.pose_init.amortise_encoder_steps must be non-negative, got -1"):
        train.validate_config(config)


def test_an_amortisation_of_no_steps_leaves_the_variables_and_reports_no_angle():
    model_spec = model.ModelSpec()
    variables = jax.jit(lambda key: model.init_variables(model_spec, key=key))(jax.random.key(0))
    frames = np.zeros((1, 3, 28, 28, 3), np.uint8)
    targets = np.broadcast_to(np.eye(3, dtype=np.float32), (1, 3, 3, 3))
    spec = pose_init.PoseInitSpec(amortise_steps=0, amortise_encoder_steps=0)
    trained, figures = pose_init.amortise(spec, model_spec, variables, frames, targets, key=jax.random.key(1),
                                          show_progress=False)  # fmt: skip
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, jax.device_get(trained), jax.device_get(variables))))
    assert np.isnan(figures["rotation_loss_rad"]) and "reconstruction_mse" not in figures


def test_label_fit_inertia_is_recorded_only_when_set_and_changes_the_label_stage_and_the_next():
    images = np.zeros((3, 4, 8, 8, 3), np.uint8)
    base = pose_init.stage_settings(pose_init.PoseInitSpec(), images)
    assert "label_fit_inertia" not in base["label"]  # caches made before the option still match
    fitted = pose_init.stage_settings(pose_init.PoseInitSpec(label_fit_inertia=True), images)
    assert pose_init._changed_fields(base["label"], fitted["label"]) == ["label_fit_inertia"]
    assert fitted["refine"] == base["refine"]
    assert pose_init._changed_fields(base["amortise"], fitted["amortise"]) == ["label_fit_inertia"]


def test_a_label_stage_that_fits_j_gives_the_model_its_j(pose_first_run, tmp_path, monkeypatch):
    config, first, _ = pose_first_run
    config = config.copy_and_resolve_references()
    second = tmp_path / "second"
    second.joinpath(train.POSE_INIT_DIR).mkdir(parents=True)
    for name in ("search.npz", "refine.npz", "report.json"):
        shutil.copy(first / train.POSE_INIT_DIR / name, second / train.POSE_INIT_DIR / name)
    with config.unlocked():
        config.pose_init.label_fit_inertia = True
        config.training.num_steps = 1
    monkeypatch.setattr(pose_search, "discover_poses", lambda *a, **k: pytest.fail("the search ran again"))
    train.train_and_evaluate(config, second)
    cache = second / train.POSE_INIT_DIR
    report = json.loads((cache / "report.json").read_text())
    assert report["label"]["settings"]["label_fit_inertia"] is True
    with np.load(cache / "label.npz") as labels, np.load(cache / "refine.npz") as refined:
        label_inertia, refine_inertia = labels["inertia"], refined["inertia"]
        assert labels["rotations"].shape == (7, 12, 3, 3)
    np.testing.assert_allclose(np.linalg.eigvalsh(label_inertia), report["label"]["normalised_moments"], atol=1e-12)
    assert np.isclose(np.trace(label_inertia), 1.0)
    assert np.abs(label_inertia - refine_inertia).max() > 1e-6  # fitted afresh, not held
    stored = flax.serialization.msgpack_restore((cache / "amortised.msgpack").read_bytes())
    start = np.asarray(inertia.spd_from_params(stored["params"]["inertia"]))
    np.testing.assert_allclose(start, pose_init.physical_inertia(label_inertia), atol=1e-5)


def test_encode_trajectories_encodes_each_frame_with_the_frames_before_it():
    model_spec = model.ModelSpec(encoder_context=3)
    variables = jax.jit(lambda key: model.init_variables(model_spec, key=key))(jax.random.key(0))
    frames = np.random.default_rng(0).integers(0, 256, (3, 5, 28, 28, 3), dtype=np.uint8)
    encoded = pose_init.encode_trajectories(model_spec, variables, frames, chunk=2)
    assert encoded.shape == (3, 3, 3, 3)
    for trajectory in range(3):
        for frame in range(2, 5):  # the stack written out: frames t-2, t-1, t on the channels
            stack = np.concatenate([frames[trajectory, t] for t in (frame - 2, frame - 1, frame)], -1) / 255.0
            expected, _ = model.encode(model_spec, variables, jnp.asarray(stack[None], jnp.float32))
            np.testing.assert_allclose(encoded[trajectory, frame - 2], np.asarray(expected[0]), atol=1e-5)


def test_relabel_fits_rollouts_through_the_encodings_and_keeps_the_searched_labels():
    model_spec = model.ModelSpec(encoder_context=2)
    variables = jax.jit(lambda key: model.init_variables(model_spec, key=key))(jax.random.key(0))
    frames = np.random.default_rng(1).integers(0, 256, (3, 6, 28, 28, 3), dtype=np.uint8)
    labels = ScipyRotation.random(18, random_state=2).as_matrix().astype(np.float32).reshape(3, 6, 3, 3)
    held = np.diag([0.25, 0.35, 0.4])
    spec = pose_init.PoseInitSpec(relabel_rounds=1, relabel_encoder_steps=0, amortise_batch=4)
    trained, relabelled, used, figures = pose_init.relabel(
        spec, model_spec, variables, frames, labels, held, kept=1, key=jax.random.key(0), show_progress=False
    )
    np.testing.assert_array_equal(relabelled[0], labels[0])  # a searched trajectory keeps its label
    np.testing.assert_array_equal(used, held)  # J held
    # The reference: the same fit through the encodings, with the frame before the context labelled.
    observed = labels[1:].copy()
    observed[:, 1:] = pose_init.encode_trajectories(model_spec, variables, frames[1:])
    fit_spec = dataclasses.replace(spec.fit, fit_inertia=False, inertia_starts=1)
    fit = trajectory_fit.fit_trajectories(observed, fit_spec, params=trajectory_fit.initial_params(observed, held))
    np.testing.assert_allclose(relabelled[1:], fit.rotations, atol=1e-6)
    # Each new label is a rigid-body rollout with the held J: a rotation obeying Euler's equations.
    np.testing.assert_allclose(np.swapaxes(relabelled, -1, -2) @ relabelled, np.broadcast_to(np.eye(3), labels.shape),
                               atol=1e-5)  # fmt: skip
    (round_figures,) = figures["rounds"]
    angles = ScipyRotation.from_matrix(
        (np.swapaxes(fit.rotations, -1, -2) @ labels[1:]).reshape(-1, 3, 3).astype(np.float64)
    ).magnitude()
    np.testing.assert_allclose(round_figures["label_change_median_rad"], np.median(angles), atol=1e-4)
    np.testing.assert_allclose(round_figures["fit_median_rad"], np.median(fit.residual_rad[:, 1:]), atol=1e-6)
    # No regression steps: the variables are as they were.
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, jax.device_get(trained), jax.device_get(variables))))
    # Every trajectory searched: nothing to relabel, nothing changed.
    same, kept_labels, _, nothing = pose_init.relabel(
        dataclasses.replace(spec, relabel_encoder_steps=5), model_spec, variables, frames, labels, held, kept=3,
        key=jax.random.key(0), show_progress=False,
    )  # fmt: skip
    np.testing.assert_array_equal(kept_labels, labels)
    assert nothing == {"rounds": []} and same is variables


def test_the_relabel_stage_trains_the_encoder_alone_on_its_labels_and_is_cached(pose_first_run, tmp_path, monkeypatch):
    config, first, _ = pose_first_run
    config = config.copy_and_resolve_references()
    second = tmp_path / "second"
    second.joinpath(train.POSE_INIT_DIR).mkdir(parents=True)
    for name in ("search.npz", "refine.npz", "label.npz", "amortised.msgpack", "report.json"):
        shutil.copy(first / train.POSE_INIT_DIR / name, second / train.POSE_INIT_DIR / name)
    with config.unlocked():
        config.pose_init.relabel_rounds = 1
        config.pose_init.relabel_encoder_steps = 2
        config.training.num_steps = 1
    monkeypatch.setattr(pose_search, "discover_poses", lambda *a, **k: pytest.fail("the search ran again"))
    train.train_and_evaluate(config, second)
    cache = second / train.POSE_INIT_DIR
    report = json.loads((cache / "report.json").read_text())
    assert report["relabel"]["settings"]["relabel_rounds"] == 1
    assert len(report["relabel"]["rounds"]) == 1
    with np.load(cache / "label.npz") as labels, np.load(cache / "relabel.npz") as relabelled:
        old, new = labels["rotations"], relabelled["rotations"]
    assert new.shape == old.shape == (7, 12, 3, 3)
    np.testing.assert_array_equal(new[:2], old[:2])  # the two searched trajectories keep their refined labels
    assert np.abs(new[2:] - old[2:]).max() > 1e-3
    amortised = flax.serialization.msgpack_restore((cache / "amortised.msgpack").read_bytes())
    stored = flax.serialization.msgpack_restore((cache / "relabelled.msgpack").read_bytes())
    for name, should_move in (("encoder", True), ("decoder", False)):
        moved = max(jax.tree.leaves(jax.tree.map(lambda a, b: np.abs(np.asarray(a) - np.asarray(b)).max(),
                                                 stored["params"][name], amortised["params"][name])))  # fmt: skip
        assert (moved > 0) == should_move, name
    # The stage's own settings change its record alone; the amortisation's cache still matches.
    images = np.zeros((3, 4, 8, 8, 3), np.uint8)
    spec = train.pose_init_spec_from_config(config)
    longer = pose_init.stage_settings(dataclasses.replace(spec, relabel_encoder_steps=3), images)
    base = pose_init.stage_settings(spec, images)
    assert pose_init._changed_fields(base["relabel"], longer["relabel"]) == ["relabel_encoder_steps"]
    assert base["amortise"] == longer["amortise"]


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("relabel_rounds", -1, "config.pose_init.relabel_rounds must be non-negative, got -1"),
        ("relabel_encoder_steps", -2, "config.pose_init.relabel_encoder_steps must be non-negative, got -2"),
        ("relabel_learning_rate", 0.0, "config.pose_init.relabel_learning_rate must be finite and positive, got 0.0"),
    ],
)
def test_bad_relabel_settings_are_named_before_work_starts(tiny_dataset, field, value, message):
    config = test_config.get_config()
    with config.unlocked():
        config.dataset.path = str(tiny_dataset)
        config.pose_init.update(TINY_POSE_INIT)
        config.pose_init[field] = value
    with pytest.raises(ValueError, match=message):
        train.validate_config(config)


def test_the_final_labels_are_the_relabel_stage_s_when_it_runs_and_the_label_stage_s_otherwise(tmp_path):
    labelled = np.random.default_rng(0).normal(size=(3, 6, 3, 3)).astype(np.float32)
    relabelled = labelled + 1.0
    spec = pose_init.PoseInitSpec()
    assert spec.relabel_rounds == 0 and pose_init.final_labels(spec, tmp_path) is None
    pose_init._save_arrays(tmp_path / "label.npz", rotations=labelled, count=np.asarray(3))
    pose_init._save_arrays(tmp_path / "relabel.npz", rotations=relabelled, inertia=np.eye(3), count=np.asarray(3))
    np.testing.assert_array_equal(pose_init.final_labels(spec, tmp_path), labelled)
    relabel = dataclasses.replace(spec, relabel_rounds=1)
    np.testing.assert_array_equal(pose_init.final_labels(relabel, tmp_path), relabelled)
    (tmp_path / "relabel.npz").unlink()
    assert pose_init.final_labels(relabel, tmp_path) is None


def test_a_run_s_rigid_body_round_starts_from_the_label_stage_s_labels(pose_first_run, tmp_path, monkeypatch):
    config, first, _ = pose_first_run
    config = config.copy_and_resolve_references()
    second = tmp_path / "labels"
    shutil.copytree(first / train.POSE_INIT_DIR, second / train.POSE_INIT_DIR)
    with config.unlocked():
        config.training.num_steps = 1
        config.decoder_refit.update(
            steps=2, rigid_rounds=1, rigid_steps=2, rigid_window=100, rigid_fit_steps=0, rigid_start="labels"
        )
    given = []
    real_starts = decoder_refit.label_starts

    def recording(labels, *args, **kwargs):
        given.append(np.asarray(labels))
        return real_starts(labels, *args, **kwargs)

    monkeypatch.setattr(decoder_refit, "label_starts", recording)
    train.train_and_evaluate(config, second)
    with np.load(second / train.POSE_INIT_DIR / "label.npz") as stored:  # no relabel stage in this run
        expected = stored["rotations"]
    (labels,) = given  # the frames the encoder sees with their context
    context = int(config.model.get("encoder_context", 1)) - 1
    np.testing.assert_array_equal(labels, expected[:, context:])
    (round_figures,) = decoder_refit.finished_report(second / decoder_refit.REFIT_DIR)["rigid_rounds"]
    assert round_figures["windows"] == len(expected) and "starts_through_encodings" in round_figures
