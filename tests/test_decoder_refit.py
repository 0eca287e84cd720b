"""so3jax.decoder_refit: Adam on the decoder's MSE at the encoder's rotations, its resume, and its use by a run."""

import dataclasses
import json

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as ScipyRotation

from experiments.configs import test as test_config
from so3jax import atomic, data, decoder_refit, evaluate, inertia, model, pose_init, report, so3, train
from tests.test_dynamics import reference_solution


@pytest.fixture(scope="module")
def start():
    """Model variables and a few 6-frame trajectories of random frames."""
    spec = model.ModelSpec()
    variables = jax.device_get(jax.jit(lambda key: model.init_variables(spec, key=key))(jax.random.key(0)))
    frames = np.random.default_rng(0).integers(0, 256, (3, 6, 28, 28, 3), dtype=np.uint8)
    return spec, variables, frames


def _leaves_equal(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), a, b)))


def _killed_after_saving(monkeypatch, step: int, run) -> None:
    """Runs ``run()`` with the refit's state saves intact up to step ``step``'s, killed right after it."""
    real_write = atomic.write_bytes

    def write_then_die(path, payload):
        real_write(path, payload)
        if path.name == "state.msgpack" and int(flax.serialization.msgpack_restore(payload)["state"]["step"]) == step:
            raise KeyboardInterrupt

    monkeypatch.setattr(decoder_refit.atomic, "write_bytes", write_then_die)
    with pytest.raises(KeyboardInterrupt):
        run()
    monkeypatch.setattr(decoder_refit.atomic, "write_bytes", real_write)


def test_the_refit_step_is_adam_s_first_step_on_the_decoder_mse_at_the_given_rotations(start):
    spec, variables, frames = start
    rotations = ScipyRotation.random(18, random_state=1).as_matrix().astype(np.float32).reshape(3, 6, 3, 3)
    refit = decoder_refit.RefitSpec(steps=1, batch=5, learning_rate=1e-3)
    optimizer, step = decoder_refit.make_refit_step(refit, spec, variables, frames, rotations)
    decoder = variables["params"]["decoder"]
    key = jax.random.key(4)
    moved, _, _, mse = step(decoder, variables["batch_stats"]["decoder"], optimizer.init(decoder), key)

    # The reference: the same draw of frames (uniform over the 18), their MSE, its gradient.
    index = np.asarray(jax.random.randint(key, (5,), 0, 18))
    images = frames.reshape(18, 28, 28, 3)[index] / 255.0
    inputs = rotations.reshape(18, 3, 3)[index]

    def reference(decoder_params):
        full = {"params": {**variables["params"], "decoder": decoder_params}, "batch_stats": variables["batch_stats"]}
        decoded, _ = model.decode(spec, full, jnp.asarray(inputs), train=True)
        return jnp.mean((decoded - images) ** 2)

    np.testing.assert_allclose(mse, jax.jit(reference)(decoder), rtol=1e-5)
    grads = jax.jit(jax.grad(reference))(decoder)
    for after, before, grad in zip(
        jax.tree.leaves(moved), jax.tree.leaves(decoder), jax.tree.leaves(grads), strict=True
    ):
        grad = np.asarray(grad, np.float64)
        clear = np.abs(grad) > 1e-5
        change = np.asarray(after, np.float64) - np.asarray(before, np.float64)
        np.testing.assert_allclose(change[clear], -1e-3 * grad[clear] / (np.abs(grad[clear]) + 1e-8), rtol=2e-4)


def test_a_refit_lowers_the_floor_moves_the_decoder_alone_and_resumes_to_the_same_result(start, tmp_path, monkeypatch):
    spec, variables, frames = start
    refit = decoder_refit.RefitSpec(steps=6, batch=8, learning_rate=3e-3, checkpoint_every=2)
    key = jax.random.key(1)
    straight, figures = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "straight", show_progress=False
    )
    assert figures["steps"] == 6 and figures["start"] == decoder_refit.fingerprint(variables)
    assert _leaves_equal(straight["params"]["encoder"], variables["params"]["encoder"])
    assert _leaves_equal(straight["params"]["inertia"], variables["params"]["inertia"])
    assert _leaves_equal(straight["batch_stats"]["encoder"], variables["batch_stats"]["encoder"])
    assert not _leaves_equal(straight["params"]["decoder"], variables["params"]["decoder"])

    # The floor: every frame with its context decoded at its own encoding, before and after.
    encoded = pose_init.encode_trajectories(spec, variables, frames)

    def floor(candidate):
        decoded, _ = model.decode(spec, candidate, jnp.asarray(encoded.reshape(-1, 3, 3)))
        return float(np.mean((np.asarray(decoded) - frames.reshape(-1, 28, 28, 3) / 255.0) ** 2))

    assert floor(straight) < floor(variables)

    # Killed after the step-4 save: the rerun says where it resumes and ends where the straight run did.
    _killed_after_saving(
        monkeypatch, 4,
        lambda: decoder_refit.refit_decoder(
            refit, spec, variables, frames, key=key, cache_dir=tmp_path / "killed", show_progress=False
        ),
    )  # fmt: skip
    lines = []
    resumed, _ = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "killed", show_progress=False, log=lines.append
    )
    assert "decoder refit: resumed from step 4 of 6" in lines
    assert _leaves_equal(resumed, straight)
    assert not (tmp_path / "killed" / "state.msgpack").exists()  # a finished refit keeps its result only

    # A finished refit is reused as it is; it applies to its start, and to no other variables.
    again, _ = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "killed", show_progress=False,
        log=lambda line: pytest.fail(f"the finished refit ran again: {line}"),
    )  # fmt: skip
    assert _leaves_equal(again, straight)
    applied, applied_figures = decoder_refit.apply(tmp_path / "straight", variables)
    assert _leaves_equal(applied, straight) and applied_figures["decoder"] == figures["decoder"]
    other = jax.tree.map(np.copy, variables)
    first_leaf = jax.tree.leaves(other["params"]["encoder"])[0]
    first_leaf.flat[0] += 1.0
    assert decoder_refit.apply(tmp_path / "straight", other) is None
    # Refitting from those other variables starts afresh, saying so.
    lines = []
    decoder_refit.refit_decoder(
        refit, spec, other, frames, key=key, cache_dir=tmp_path / "straight", show_progress=False, log=lines.append
    )
    assert any("starting it afresh" in line for line in lines)
    assert json.loads((tmp_path / "straight" / "report.json").read_text())["settings"]["start"] == (
        decoder_refit.fingerprint(other)
    )


def test_rigid_body_rounds_train_on_windows_fitted_through_the_refit_s_decoder_and_resume(start, tmp_path, monkeypatch):
    spec, variables, frames = start
    refit = decoder_refit.RefitSpec(
        steps=2, batch=4, learning_rate=3e-3, checkpoint_every=2,
        rigid_rounds=1, rigid_steps=4, rigid_window=5, rigid_stride=2, rigid_fit_steps=1,
        rigid_max_angle=np.pi,  # an untrained decoder's fits end anywhere: keep none of the encodings
    )  # fmt: skip
    key = jax.random.key(2)
    straight, figures = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "straight", show_progress=False
    )
    (round_figures,) = figures["rigid_rounds"]
    assert round_figures["windows"] == 3 * 2 and np.isfinite(round_figures["mse"])  # windows at frames 0 and 1
    # A finished refit keeps its result, and its last round's labels for a regression of the encoder.
    assert [path.name for path in (tmp_path / "straight").glob("rigid_*.npz")] == ["rigid_0.npz"]

    # Killed in the round, after its labels and the step-4 save: the rerun resumes there.
    _killed_after_saving(
        monkeypatch, 4,
        lambda: decoder_refit.refit_decoder(
            refit, spec, variables, frames, key=key, cache_dir=tmp_path / "killed", show_progress=False
        ),
    )  # fmt: skip
    # The round's labels are the windows fitted through the decoder of the refit's 2 steps.
    base, _ = decoder_refit.refit_decoder(
        dataclasses.replace(refit, rigid_rounds=0), spec, variables, frames, key=key,
        cache_dir=tmp_path / "base", show_progress=False,
    )  # fmt: skip
    encoded = pose_init.encode_trajectories(spec, variables, frames)
    expected, _ = decoder_refit.rigid_window_labels(
        evaluate.forward_mode_renderer(spec, base), encoded, frames,
        np.asarray(inertia.spd_from_params(variables["params"]["inertia"])),
        window=5, stride=2, fit_steps=1, frame_dt=spec.frame_dt, solver=spec.solver, substeps=spec.rk4_substeps,
    )  # fmt: skip
    with np.load(tmp_path / "killed" / "rigid_0.npz") as stored:
        np.testing.assert_allclose(stored["rotations"], expected, atol=1e-5)
        assert not np.allclose(stored["rotations"], encoded, atol=1e-3)
    lines = []
    resumed, resumed_figures = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "killed", show_progress=False, log=lines.append
    )
    assert "decoder refit: resumed from step 4 of 6" in lines
    assert not any("rigid-body round" in line for line in lines)  # the labels were read back, not refitted
    assert _leaves_equal(resumed, straight)
    assert resumed_figures["rigid_rounds"][0]["windows"] == 6
    # The round asked of the finished refit without it continues from its decoder, not afresh.
    lines = []
    continued, _ = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "base", show_progress=False, log=lines.append
    )
    assert any("continuing the finished refit" in line for line in lines)
    assert not any("afresh" in line for line in lines) and _leaves_equal(continued, straight)
    config = test_config.get_config()
    with config.unlocked():
        config.decoder_refit.rigid_rounds = 1
    assert report.method_label(spec, config, refit_steps=2, refit_rounds=1).endswith(
        "(decoder refit 2 steps and 1 rigid-body round)"
    )


def test_the_fingerprint_follows_the_values_not_the_dict_order():
    a = {"x": np.arange(3, dtype=np.float32), "y": {"z": np.ones((2, 2), np.float32)}}
    b = {"y": {"z": np.ones((2, 2), np.float32)}, "x": np.arange(3, dtype=np.float32)}
    assert decoder_refit.fingerprint(a) == decoder_refit.fingerprint(b)
    c = {"x": np.arange(3, dtype=np.float32), "y": {"z": np.full((2, 2), 1.0 + 1e-7, np.float32)}}
    assert decoder_refit.fingerprint(c) != decoder_refit.fingerprint(a)
    assert decoder_refit.fingerprint({"x": a["x"].astype(np.float64), "y": a["y"]}) != decoder_refit.fingerprint(a)


def test_a_run_refits_its_decoder_and_evaluation_restores_it(tiny_dataset, tmp_path):
    config = test_config.get_config()
    with config.unlocked():
        config.dataset.path = str(tiny_dataset)
        config.training.num_steps = 2
        config.decoder_refit.steps = 3
        config.decoder_refit.batch_size = 4
    workdir = tmp_path / "run"
    state = train.train_and_evaluate(config, workdir)
    spec = train.model_spec_from_config(config, data.load_dataset(tiny_dataset))
    variables, step, refit = report.restore_variables(spec, config, workdir, "latest", notify=pytest.fail)
    assert step == 2 and refit["steps"] == 3
    assert _leaves_equal(variables["params"], jax.device_get(state.params))
    assert _leaves_equal(variables["batch_stats"], jax.device_get(state.batch_stats))
    label = report.method_label(spec, config, refit_steps=refit["steps"])
    assert label.endswith("(decoder refit 3 steps)")
    # The checkpoint itself keeps the fine-tuning's decoder: the refit is on top of it.
    (workdir / decoder_refit.REFIT_DIR / "report.json").unlink()
    plain, _, none = report.restore_variables(spec, config, workdir, "latest", notify=pytest.fail)
    assert none is None and _leaves_equal(plain["params"]["encoder"], variables["params"]["encoder"])
    assert not _leaves_equal(plain["params"]["decoder"], variables["params"]["decoder"])


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("steps", -1, "config.decoder_refit.steps must be a non-negative integer, got -1"),
        ("batch_size", 0, "config.decoder_refit.batch_size must be a positive integer, got 0"),
        ("checkpoint_every", 0, "config.decoder_refit.checkpoint_every must be a positive integer, got 0"),
        ("learning_rate", float("nan"), "config.decoder_refit.learning_rate must be finite and positive, got nan"),
        ("rigid_rounds", -1, "config.decoder_refit.rigid_rounds must be a non-negative integer, got -1"),
        ("rigid_steps", 0, "config.decoder_refit.rigid_steps must be a positive integer, got 0"),
        ("rigid_window", 4, "config.decoder_refit.rigid_window must be an integer >= 5, got 4"),
        ("rigid_stride", 0, "config.decoder_refit.rigid_stride must be a positive integer, got 0"),
        ("rigid_learning_rate", 0.0, "config.decoder_refit.rigid_learning_rate must be finite and positive, got 0.0"),
        ("rigid_max_angle", 4.0, "config.decoder_refit.rigid_max_angle must be in (0, pi] radians, got 4.0"),
        ("rigid_max_angle", 0, "config.decoder_refit.rigid_max_angle must be in (0, pi] radians, got 0"),
        ("encoder_steps", -2, "config.decoder_refit.encoder_steps must be a non-negative integer, got -2"),
        (
            "encoder_learning_rate",
            -1e-3,
            "config.decoder_refit.encoder_learning_rate must be finite and positive, got -0.001",
        ),
        (
            "encoder_steps",
            10,
            "config.decoder_refit.encoder_steps=10 regresses the encoder onto the last rigid-body round's labels, "
            "but config.decoder_refit.rigid_rounds is 0",
        ),
        (
            "rigid_start",
            "ends",
            "config.decoder_refit.rigid_start must be 'middle', 'trajectory' or 'labels', got 'ends'",
        ),
    ],
)
def test_bad_refit_settings_are_named_before_work_starts(field, value, message):
    config = test_config.get_config()
    with config.unlocked():
        config.decoder_refit[field] = value
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
        train.validate_config(config)


def test_a_refit_recorded_before_the_window_start_was_a_setting_reads_as_the_middle_start(tmp_path):
    # Reports written before ``rigid_start`` existed were made from the middle encodings: a
    # finished refit of such a run is still the refit of the same settings, not redone.
    spec = decoder_refit.RefitSpec(steps=2, rigid_rounds=1)
    settings = decoder_refit._settings(spec, "a fingerprint", np.zeros((1, 6, 4, 4, 3), np.uint8))
    recorded = {name: value for name, value in settings.items() if name != "rigid_start"}
    (tmp_path / "report.json").write_text(json.dumps({"settings": recorded}))
    assert decoder_refit._read_report(tmp_path)["settings"] == settings
    trajectory = decoder_refit._settings(
        dataclasses.replace(spec, rigid_start="trajectory"), "a fingerprint", np.zeros((1, 6, 4, 4, 3), np.uint8)
    )
    assert decoder_refit._read_report(tmp_path)["settings"] != trajectory


def test_whole_trajectory_rounds_make_their_starts_once_and_a_continuation_makes_them_again_to_the_same_result(
    start, tmp_path
):
    spec, variables, frames = start
    refit = decoder_refit.RefitSpec(
        steps=2, batch=4, learning_rate=3e-3, checkpoint_every=2, rigid_rounds=2, rigid_steps=2,
        rigid_window=100, rigid_stride=2, rigid_fit_steps=1, rigid_max_angle=np.pi, rigid_start="trajectory",
    )  # fmt: skip
    key = jax.random.key(2)
    straight, figures = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "straight", show_progress=False
    )
    first, second = figures["rigid_rounds"]
    assert first["windows"] == second["windows"] == len(frames)  # one window a trajectory
    assert first["start_seconds"] > 0 and second["start_seconds"] == 0  # made once, then passed on
    decoder_refit.refit_decoder(
        dataclasses.replace(refit, rigid_rounds=1), spec, variables, frames, key=key,
        cache_dir=tmp_path / "continued", show_progress=False,
    )  # fmt: skip
    continued, continued_figures = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "continued", show_progress=False
    )
    assert continued_figures["rigid_rounds"][1]["start_seconds"] > 0  # a new call (a new process) makes them again
    assert _leaves_equal(continued, straight)


def test_a_round_started_from_labels_fits_its_windows_from_the_labels_paths(start, tmp_path, monkeypatch):
    # With no pixel iterations a window's labels are its start's rollout: from rigid-body
    # labels (scipy's float64 paths with the model's J), those paths themselves. The
    # encoder stands in as one that learnt the labels: their paths turned 0.05 rad.
    spec, variables, frames = start
    context = spec.context_frames
    inertia_tensor = np.asarray(inertia.spd_from_params(variables["params"]["inertia"]), np.float64)
    rng = np.random.default_rng(3)
    labels = np.stack([
        reference_solution(
            ScipyRotation.random(random_state=seed).as_quat(scalar_first=True),
            inertia_tensor @ (0.2 * rng.normal(size=3)), np.linalg.inv(inertia_tensor),
            spec.frame_dt * np.arange(frames.shape[1]),
        )[0]
        for seed in range(len(frames))
    ])  # fmt: skip
    refit = decoder_refit.RefitSpec(
        steps=2, batch=4, learning_rate=3e-3, checkpoint_every=2, rigid_rounds=1, rigid_steps=2,
        rigid_window=100, rigid_fit_steps=0, rigid_max_angle=np.pi, rigid_start="labels",
    )  # fmt: skip
    with pytest.raises(ValueError, match="rigid_start 'labels' needs the pose-first stage's labels"):
        decoder_refit.refit_decoder(refit, spec, variables, frames, key=jax.random.key(2), cache_dir=tmp_path / "none")
    turn = ScipyRotation.from_rotvec([0.05, 0.0, 0.0]).as_matrix()
    encoded = (labels[:, context:] @ turn).astype(np.float32)
    monkeypatch.setattr(decoder_refit.pose_init, "encode_trajectories", lambda *args, **kwargs: encoded)
    trained_on = []
    real_make = decoder_refit.make_refit_step

    def recording(phase, model_spec, variables, frames, inputs):
        trained_on.append(np.asarray(inputs))
        return real_make(phase, model_spec, variables, frames, inputs)

    monkeypatch.setattr(decoder_refit, "make_refit_step", recording)
    _, figures = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=jax.random.key(2), cache_dir=tmp_path / "labels", labels=labels,
        show_progress=False,
    )  # fmt: skip
    (round_figures,) = figures["rigid_rounds"]
    assert round_figures["windows"] == len(frames) and round_figures["starts_through_encodings"] == 0
    refit_inputs, round_labels = trained_on
    np.testing.assert_array_equal(refit_inputs, encoded)
    angles = so3.rotation_angle(jnp.asarray(np.swapaxes(round_labels, -1, -2) @ labels[:, context:], jnp.float32))
    assert float(jnp.max(angles)) < 1e-4


def test_a_labels_start_without_the_pose_first_stage_is_named_before_work_starts():
    config = test_config.get_config()
    with config.unlocked():
        config.pose_init.enabled = False
        config.decoder_refit.rigid_rounds = 1
        config.decoder_refit.rigid_start = "labels"
    with pytest.raises(ValueError, match=r"rigid_start='labels' .* needs config\.pose_init\.enabled"):
        train.validate_config(config)


def test_the_encoder_s_regression_fits_each_frame_to_its_own_label():
    # A two-frame encoder: the labels are of frames 1.., and each frame must learn its own
    # (random rotations, so a label one frame off is as far as any other).
    spec = model.ModelSpec(encoder_context=2)
    variables = jax.device_get(jax.jit(lambda key: model.init_variables(spec, key=key))(jax.random.key(0)))
    frames = np.random.default_rng(0).integers(0, 256, (3, 6, 28, 28, 3), dtype=np.uint8)
    encodings = pose_init.encode_trajectories(spec, variables, frames)
    labels = ScipyRotation.random(15, random_state=3).as_matrix().astype(np.float32).reshape(3, 5, 3, 3)
    refit = decoder_refit.RefitSpec(rigid_rounds=1, batch=15, encoder_steps=60, encoder_learning_rate=3e-3)
    regressed, figures = decoder_refit.regress_encoder(
        refit, spec, variables, frames, labels, encodings, key=jax.random.key(1)
    )
    after = pose_init.encode_trajectories(spec, regressed, frames)
    angles = ScipyRotation.from_matrix(
        (np.swapaxes(after, -1, -2) @ labels).reshape(-1, 3, 3).astype(np.float64)
    ).magnitude()
    assert figures["steps"] == 60 and figures["to_labels_before_rad"] > 1.5
    np.testing.assert_allclose(figures["to_labels_after_rad"], angles.mean(), rtol=1e-5)
    assert angles.mean() < 0.4
    shifted = ScipyRotation.from_matrix((np.swapaxes(after[:, 1:], -1, -2) @ labels[:, :-1]).reshape(-1, 3, 3))
    assert shifted.magnitude().mean() > 1.5
    for name in ("decoder", "inertia"):
        assert _leaves_equal(regressed["params"][name], variables["params"][name])
    assert _leaves_equal(regressed["batch_stats"]["decoder"], variables["batch_stats"]["decoder"])
    with pytest.raises(ValueError, match="must be those of frames 1.. of the training frames"):
        decoder_refit.regress_encoder(refit, spec, variables, frames, labels[:, 1:], encodings, key=jax.random.key(1))


def test_the_encoder_regresses_after_the_rounds_resumes_continues_and_is_applied(start, tmp_path, monkeypatch):
    spec, variables, frames = start
    refit = decoder_refit.RefitSpec(
        steps=2, batch=4, learning_rate=3e-3, checkpoint_every=2, rigid_rounds=1, rigid_steps=2, rigid_window=5,
        rigid_stride=2, rigid_fit_steps=1, rigid_max_angle=np.pi, encoder_steps=3, encoder_learning_rate=1e-3,
    )  # fmt: skip
    with pytest.raises(ValueError, match="encoder_steps regresses the encoder .* needs rigid_rounds >= 1"):
        dataclasses.replace(refit, rigid_rounds=0)
    key = jax.random.key(5)
    straight, figures = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "straight", show_progress=False
    )
    without, without_figures = decoder_refit.refit_decoder(
        dataclasses.replace(refit, encoder_steps=0), spec, variables, frames, key=key,
        cache_dir=tmp_path / "without", show_progress=False,
    )  # fmt: skip
    # The decoder is the rounds' and J the model's; the encoder is the regression, from the
    # fine-tuned one, onto the round's labels (kept on disk), with its own key.
    assert _leaves_equal(straight["params"]["decoder"], without["params"]["decoder"])
    assert _leaves_equal(straight["batch_stats"]["decoder"], without["batch_stats"]["decoder"])
    assert _leaves_equal(straight["params"]["inertia"], variables["params"]["inertia"])
    assert _leaves_equal(without["params"]["encoder"], variables["params"]["encoder"])
    with np.load(tmp_path / "without" / "rigid_0.npz") as stored:
        labels = stored["rotations"]
    encoded = pose_init.encode_trajectories(spec, variables, frames)
    expected, expected_figures = decoder_refit.regress_encoder(
        refit, spec, without, frames, labels, encoded, key=jax.random.fold_in(key, refit.total_steps)
    )
    assert _leaves_equal(straight, expected)
    regression = figures["encoder_regression"]
    assert regression["steps"] == 3 and "encoder_regression" not in without_figures
    assert regression["to_labels_after_rad"] == expected_figures["to_labels_after_rad"]
    assert regression["to_labels_before_rad"] == expected_figures["to_labels_before_rad"]
    assert figures["mse"] == without_figures["mse"]  # the decoder's last steps, as without

    # Killed after the decoder's last step: the rerun regresses again from there, to the same result.
    _killed_after_saving(
        monkeypatch, refit.total_steps,
        lambda: decoder_refit.refit_decoder(
            refit, spec, variables, frames, key=key, cache_dir=tmp_path / "killed", show_progress=False
        ),
    )  # fmt: skip
    lines = []
    resumed, resumed_figures = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "killed", show_progress=False, log=lines.append
    )
    assert f"decoder refit: resumed from step {refit.total_steps} of {refit.total_steps}" in lines
    assert _leaves_equal(resumed, straight) and resumed_figures["mse"] == figures["mse"]

    # The finished refit without the regression continues with it alone: no round fitted again.
    lines = []
    continued, continued_figures = decoder_refit.refit_decoder(
        refit, spec, variables, frames, key=key, cache_dir=tmp_path / "without", show_progress=False, log=lines.append
    )
    assert any("continuing the finished refit" in line and "the encoder's regression" in line for line in lines)
    assert not any("rigid-body round" in line or "afresh" in line for line in lines)
    assert _leaves_equal(continued, straight) and continued_figures["mse"] == figures["mse"]

    # Applied to its start it gives the regressed encoder with the decoder; to no other variables.
    applied, applied_figures = decoder_refit.apply(tmp_path / "straight", variables)
    assert _leaves_equal(applied, straight) and applied_figures["encoder_regression"] == regression
    (tmp_path / "straight" / "encoder.msgpack").unlink()
    assert decoder_refit.apply(tmp_path / "straight", variables) is None
    config = test_config.get_config()
    label = report.method_label(spec, config, refit_steps=2, refit_rounds=1, refit_encoder_steps=3)
    assert label.endswith(
        "(decoder refit 2 steps and 1 rigid-body round, the encoder regressed onto the last round's paths (3 steps))"
    )
