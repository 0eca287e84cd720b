"""so3jax.train and so3jax.train_step on the test config: learning, sharding, NaN, refusals.

One tiny dataset is generated per test run with the datagen command line (the
`tiny_dataset` fixture of conftest.py); each run here trains a few steps of the test
config (experiments/configs/test.py) on it.
"""

import dataclasses
import json
import os
import re
import socket
import subprocess
import sys
import textwrap

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from experiments.configs import test as test_config
from so3jax import data, metrics_log, model, train, train_step, windows
from so3jax.checkpoints import RunCheckpoints
from so3jax.model import ModelSpec

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def make_config(dataset_dir, **training):
    config = test_config.get_config()
    config.dataset.path = str(dataset_dir)
    for name, value in training.items():
        section, field = name.split("__")
        config[section][field] = value
    return config


def test_train_step_traces_once_and_loss_decreases(tiny_dataset):
    dataset = data.load_dataset(tiny_dataset)
    spec = ModelSpec(image_size=28, frame_dt=float(dataset.metadata["dt"]))
    recipe = train_step.Recipe(total_steps=40, learning_rate_networks=3e-3)
    optimizer = train_step.make_optimizer(recipe)
    state = train_step.init_train_state(spec, optimizer, key=jax.random.key(0))
    # The suite compiles at LLVM's O0 (tests/conftest.py), which runs these 40 steps 10x
    # slower than O3 (74 against 7 s) for 8 s less compiling: this program is compiled at O3.
    step = jax.jit(
        chex.assert_max_traces(train_step.make_train_step(spec, optimizer, recipe), n=1),
        donate_argnums=(0,), compiler_options={"xla_backend_optimization_level": 3},
    )  # fmt: skip
    order = windows.WindowOrder(10, 12, 4, 8, seed=0)
    images = jax.numpy.asarray(dataset.images)
    totals = []
    for index in range(40):
        batch = windows.gather_windows(images, jax.numpy.asarray(order.batch(index)), 4)
        state, metrics = step(state, batch, jax.random.key(index))
        totals.append((float(metrics["ae"]), float(metrics["dyn"])))
    totals = np.asarray(totals)
    assert int(state.step) == 40 and int(state.first_nonfinite_step) == -1
    # Reconstruction and prediction errors both fall clearly over 40 steps.
    assert totals[-5:, 0].mean() < 0.7 * totals[:5, 0].mean(), totals[:, 0]
    assert totals[-5:, 1].mean() < 0.7 * totals[:5, 1].mean(), totals[:, 1]
    assert metrics["inverse_inertia"].shape == (3, 3) and metrics["normalised_moments"].shape == (3,)


def test_nonfinite_loss_stops_the_run_naming_step_and_term(tiny_dataset, tmp_path, monkeypatch):
    train.train_and_evaluate(make_config(tiny_dataset, training__num_steps=4), tmp_path)
    # From step 4 on, the energy term is NaN (as a bad inertia or an overflow would make it).
    monkeypatch.setattr(model, "energy_loss", lambda momenta, inverse_inertia: jnp.float32(jnp.nan) * jnp.sum(momenta))
    with pytest.raises(train.NonFiniteLossError, match=r"non-finite energy, total \(weighted\), gradient at step 4"):
        train.train_and_evaluate(make_config(tiny_dataset), tmp_path)
    # The last good checkpoint is untouched and nothing later was written.
    assert sorted(p.name for p in (tmp_path / "checkpoints" / "latest").iterdir() if p.name.isdigit()) == ["4"]
    # Resuming this workdir with another model's config names the workdir (no orbax trace).
    with pytest.raises(ValueError, match="cannot resume from .*checkpoints.*fresh --workdir"):
        train.train_and_evaluate(make_config(tiny_dataset, model__dynamics="lstm"), tmp_path)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("model.decoder_kind", "conv", "must be one of"),
        ("training.seq_len", 2, "must be at least 3"),
        ("training.batch_size", 0, "must be positive"),
        ("loss_weights.energy", float("inf"), "must be finite"),
        ("model.initial_inertia", (1.0, -1.0, 1.0), "must be 3 positive"),
        # No moment may exceed the sum of the other two: 1 + 1 < 3.
        ("model.initial_inertia", (1.0, 1.0, 3.0), r"\(1.0, 1.0, 3.0\) breaks the triangle inequality"),
        # 0 trained 1000 epochs before; only -1 means "use num_epochs".
        ("training.num_steps", 0, "must be positive, or -1 to train config.training.num_epochs epochs"),
        ("training.num_steps", -5, "must be positive, or -1"),
        ("optimizer.learning_rate_networks", float("inf"), "must be positive and finite"),
        ("optimizer.learning_rate_dynamics", float("nan"), "must be positive and finite"),
        ("model.rk4_substeps", 0, "must be a positive integer"),
        ("model.encoder_context", 0, "must be a positive integer"),
        # Frames 7 and 8 condition the rollout scored from frame 9: 9 frames of context would reach frame 9.
        ("model.encoder_context", 9, r"\(9\) needs 10 frames before the first scored one"),
        ("model.initial_state_frames", 1, "must be an integer of at least 2"),
        ("model.initial_state_fit_steps", -1, "must be a non-negative integer"),
        ("model.decoder_input_octaves", -1, "must be a non-negative integer"),
        ("model.decoder_hidden", (0, 120), "must be two positive integers"),
    ],
)
def test_invalid_config_values_are_named_before_work_starts(tiny_dataset, tmp_path, field, value, message):
    config = make_config(tiny_dataset)
    section, name = field.split(".")
    config[section][name] = value
    with pytest.raises(ValueError, match=f"config\\.{field} {message}"):
        train.train_and_evaluate(config, tmp_path)
    assert not (tmp_path / "checkpoints").exists()


def test_decoder_input_octaves_on_the_ray_decoder_are_named_before_work_starts(tiny_dataset, tmp_path):
    config = make_config(tiny_dataset, model__decoder_kind="ray", model__decoder_input_octaves=4)
    with pytest.raises(
        ValueError,
        match=r"config\.model\.decoder_input_octaves=4 is a field of the 'mirror' decoder, got config\.model\.decoder_kind='ray'",
    ):
        train.train_and_evaluate(config, tmp_path)
    assert not (tmp_path / "checkpoints").exists()


@pytest.mark.parametrize(
    "fields",
    [
        {"decoder_kind": "ray", "decoder_hidden": (256, 512)},
        {"dynamics": "lstm", "initial_state_frames": 3},
        {"dynamics": "neural_ode", "initial_state_fit_steps": 2},
        {"dynamics": "lstm", "initial_state_symmetry_check": True},
        {"unpool_with_ground_truth_indices": True, "initial_state_fit_steps": 2},
        {"unpool_with_ground_truth_indices": True, "encoder_context": 2},
        {"unpool_with_ground_truth_indices": True, "decoder_kind": "ray"},
    ],
)
def test_a_config_breaks_the_model_specs_rules_with_the_same_message_in_its_own_names(tiny_dataset, fields):
    # One set of rules for both: the config's message is the spec's with every field it
    # names spelled as the config spells it.
    with pytest.raises(ValueError) as from_spec:
        ModelSpec(**fields)
    config = make_config(tiny_dataset, **{f"model__{name}": value for name, value in fields.items()})
    with pytest.raises(ValueError) as from_config:
        train.validate_config(config)
    spec_fields = "|".join(field.name for field in dataclasses.fields(ModelSpec))
    expected = re.sub(rf"\b({spec_fields})\b", r"config.model.\1", str(from_spec.value))
    assert str(from_config.value) == expected


SHARDED_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    from experiments.configs import test as test_config
    from so3jax import metrics_log, train
    config = test_config.get_config()
    config.dataset.path = sys.argv[1]
    config.training.num_steps = 2
    config.training.log_every = 1
    train.train_and_evaluate(config, sys.argv[2])
    records = [r for r in metrics_log.read_metrics(sys.argv[2] + "/metrics.jsonl") if r["split"] == "train"]
    print(json.dumps({"devices": jax.device_count(), "records": records}))
    """
)


def run_sharded(dataset_dir, workdir, device_count):
    environment = dict(
        os.environ,
        XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={device_count}".strip(),
        JAX_PLATFORMS="cpu",
    )
    result = subprocess.run(
        [sys.executable, "-c", SHARDED_SCRIPT, str(dataset_dir), str(workdir)],
        cwd=REPO,
        env=environment,
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(result.stdout.strip().splitlines()[-1])


def run_two_processes(dataset_dir, workdir, devices_each):
    """`experiments.run` as two hosts would run it: two processes on localhost joined by
    `jax.distributed` (Gloo collectives on the CPU), ``devices_each`` devices a process."""
    with socket.socket() as probe:  # a free port for the coordinator
        probe.bind(("localhost", 0))
        port = probe.getsockname()[1]
    environment = dict(
        os.environ,
        XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices_each}".strip(),
        JAX_PLATFORMS="cpu",
    )
    command = [
        sys.executable, "-m", "experiments.run", "--config=experiments/configs/test.py", f"--workdir={workdir}",
        f"--config.dataset.path={dataset_dir}", "--config.training.num_steps=2", "--config.training.log_every=1",
        "--config.distributed.enabled=True", f"--config.distributed.coordinator_address=localhost:{port}",
        "--config.distributed.num_processes=2",
    ]  # fmt: skip
    processes = [
        subprocess.Popen(
            [*command, f"--config.distributed.process_id={index}"],
            cwd=REPO,
            env=environment,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )  # fmt: skip
        for index in range(2)
    ]
    try:
        outputs = [process.communicate(timeout=600)[0] for process in processes]
    finally:
        for process in processes:  # one that failed leaves the other waiting for it
            process.kill()
    for index, (process, output) in enumerate(zip(processes, outputs, strict=True)):
        assert process.returncode == 0, f"process {index} failed:\n{output[-3000:]}"
    return outputs


def test_four_devices_over_two_processes_train_as_one_device(tiny_dataset, tmp_path):
    single = run_sharded(tiny_dataset, tmp_path / "one", 1)
    # Their dataset is not on disk yet: process 0 generates it while process 1 waits.
    outputs = run_two_processes(tmp_path / "data", tmp_path / "four", devices_each=2)
    np.testing.assert_array_equal(np.load(tmp_path / "data" / "images.npy"), np.load(tiny_dataset / "images.npy"))
    assert single["devices"] == 1
    assert "process 0 of 2" in outputs[0] and "process 1 of 2" in outputs[1]
    assert outputs[0].count("CpuDevice") == 4  # the global mesh: two devices a process
    records = [r for r in metrics_log.read_metrics(tmp_path / "four" / "metrics.jsonl") if r["split"] == "train"]
    first_one, second_one = single["records"]
    first_four, second_four = records  # written once, by process 0
    for term in train_step.LOSS_TERMS + ("total", "grad_norm"):
        # Step 1 sees identical parameters: only the order of float32 sums differs (the
        # energy term, ~1e11 for an untrained encoder at dt = 1e-3 s, and the gradient it
        # dominates feel it most).
        np.testing.assert_allclose(first_four[term], first_one[term], rtol=1e-4, err_msg=term)
        # Step 2 follows one Adam update, which divides tiny gradients by their own tiny
        # RMS; rounding noise in those moves some weights by up to a learning rate.
        np.testing.assert_allclose(second_four[term], second_one[term], rtol=2e-3, err_msg=term)
    # The processes wrote one complete checkpoint together (Orbax's multi-process save).
    checkpoints = RunCheckpoints(tmp_path / "four")
    try:
        assert checkpoints.steps() == [2]
    finally:
        checkpoints.close()


def test_batch_size_must_divide_over_devices(tiny_dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(jax, "devices", lambda: [object()] * 3)
    with pytest.raises(ValueError, match="batch_size"):
        train.train_and_evaluate(make_config(tiny_dataset), tmp_path)


def test_an_existing_dataset_is_reused_only_when_it_matches_the_config(tiny_dataset):
    from experiments import datasets

    config = make_config(tiny_dataset)
    before = (tiny_dataset / "images.npy").stat().st_mtime_ns
    assert datasets.ensure_dataset(config, show_progress=False) == tiny_dataset
    assert (tiny_dataset / "images.npy").stat().st_mtime_ns == before  # not regenerated
    config.dataset.generation.num_frames = 20
    with pytest.raises(ValueError, match="num_frames=12 but config.dataset.generation.num_frames=20"):
        datasets.ensure_dataset(config, show_progress=False)


def test_an_encoder_context_reaching_a_scored_frame_is_refused_for_each_method(tiny_dataset):
    # The LSTM conditions on frames 0 .. 8: one frame of context before frame 0 is one too many.
    with pytest.raises(ValueError, match=r"encoder_context \(2\) needs 10 frames .*dynamics='lstm'"):
        train.validate_config(make_config(tiny_dataset, model__dynamics="lstm", model__encoder_context=2))
    train.validate_config(make_config(tiny_dataset, model__dynamics="neural_ode", model__encoder_context=9))


def test_an_initial_state_of_more_frames_than_the_windows_or_the_protocol_give_is_refused(tiny_dataset, tmp_path):
    with pytest.raises(ValueError, match=r"^config\.training\.seq_len must be at least 6 \(5 frames condition"):
        train.train_and_evaluate(
            make_config(tiny_dataset, training__seq_len=4, model__initial_state_frames=5), tmp_path
        )
    assert not (tmp_path / "checkpoints").exists()
    curriculum = dict(
        training__num_steps=8, training__seq_len=8, recipe__seq_len_curriculum="0:4,4:8", model__initial_state_frames=4
    )
    with pytest.raises(ValueError, match=r"^config\.recipe\.seq_len_curriculum: seq_len 4 is below 5 \(4 frames"):
        train.validate_config(make_config(tiny_dataset, **curriculum))
    # Frames 9 - 6 .. 8 condition with 6 frames and 4 of encoder context: frame 0 - 1 does not exist.
    with pytest.raises(ValueError, match=r"encoder_context \(5\) with config\.model\.initial_state_frames=6 needs "
                       r"10 frames before the first scored one"):  # fmt: skip
        train.validate_config(
            make_config(tiny_dataset, training__seq_len=8, model__encoder_context=5, model__initial_state_frames=6)
        )
    train.validate_config(
        make_config(tiny_dataset, training__seq_len=8, model__encoder_context=5, model__initial_state_frames=5)
    )
    with pytest.raises(ValueError, match=r"initial_state_frames=3 needs config\.model\.dynamics='lie_poisson'"):
        train.validate_config(make_config(tiny_dataset, model__dynamics="lstm", model__initial_state_frames=3))
    with pytest.raises(ValueError, match=r"initial_state_fit_steps=4 needs config\.model\.dynamics='lie_poisson'"):
        train.validate_config(make_config(tiny_dataset, model__dynamics="lstm", model__initial_state_fit_steps=4))
    with pytest.raises(ValueError, match=r"initial_state_fit_steps needs a decoder that draws a frame from a rotation"):
        train.validate_config(
            make_config(tiny_dataset, model__unpool_with_ground_truth_indices=True, model__initial_state_fit_steps=4)
        )


def test_a_window_longer_than_the_trajectories_names_seq_len(tiny_dataset, tmp_path):
    with pytest.raises(ValueError, match=r"^config\.training\.seq_len: a window of 20 frames is longer than the 12"):
        train.train_and_evaluate(make_config(tiny_dataset, training__seq_len=20), tmp_path)
    with pytest.raises(ValueError, match=r"a window of 10 frames and 3 of encoder context is longer than the 12"):
        train.train_and_evaluate(make_config(tiny_dataset, training__seq_len=10, model__encoder_context=4), tmp_path)
    curriculum = dict(training__num_steps=8, recipe__seq_len_curriculum="0:3,4:13")
    with pytest.raises(ValueError, match=r"^config\.recipe\.seq_len_curriculum: a window of 13 frames"):
        train.train_and_evaluate(make_config(tiny_dataset, **curriculum), tmp_path)
    assert not (tmp_path / "checkpoints").exists()


def test_an_image_size_the_decoder_cannot_make_is_refused_before_generation(tiny_dataset, tmp_path):
    config = make_config(tiny_dataset)
    config.dataset.generation.image_size = 30
    with pytest.raises(ValueError, match=r"image_size=30 does not suit config.model.decoder_kind='mirror'"):
        train.validate_config(config)
    config.model.decoder_kind = "ray"  # the ray decoder renders any size
    train.validate_config(config)


def test_a_dataset_with_a_non_physical_inertia_is_warned_about_before_training(tmp_path, monkeypatch):
    from datagen import generate
    from datagen.configs import tiny

    generation = tiny.get_config()
    generation.update(preset="paper_nu_cube", simulator="lie_poisson", allow_nonphysical_inertia=True)
    generation.update(num_trajectories=4, num_frames=6)
    out_dir = generate.generate_dataset(
        generate.request_from_config(generation, out_dir=tmp_path / "nu"), show_progress=False
    )
    true_inertia = np.linalg.inv(data.load_dataset(out_dir).inverse_inertia)
    assert np.linalg.eigvalsh(true_inertia)[0] < 0  # the paper's appendix J^-1: not positive definite

    class Stop(Exception):
        pass

    def stop(*args, **kwargs):
        raise Stop

    monkeypatch.setattr(train, "_train", stop)
    heard = []
    config = make_config(out_dir, training__seq_len=3)
    config.dataset.generation.update(preset="paper_nu_cube", num_trajectories=4, num_frames=6)
    with pytest.raises(Stop):
        train.train_and_evaluate(config, tmp_path / "run", notify=heard.append)
    assert len(heard) == 1 and "is not positive definite" in heard[0] and "allow_nonphysical_inertia" in heard[0]
    expected = np.round(np.linalg.eigvalsh(true_inertia) / np.trace(true_inertia), 4).tolist()
    assert str(expected) in heard[0]


def test_a_finished_run_says_so_and_only_writes_its_report(tiny_dataset, tmp_path):
    train.train_and_evaluate(make_config(tiny_dataset, training__num_steps=2), tmp_path)
    before = (tmp_path / "metrics.jsonl").read_text()
    heard = []
    state = train.train_and_evaluate(make_config(tiny_dataset, training__num_steps=2), tmp_path, notify=heard.append)
    assert int(state.step) == 2
    assert heard == [
        f"{tmp_path}: already finished at step 2 (of 2); nothing to train, writing the autoencoder report only"
    ]
    assert (tmp_path / "metrics.jsonl").read_text() == before


def test_a_held_group_gets_no_gradient_and_the_rest_trains_as_without_the_hold(tiny_dataset):
    # The pose-first fine-tuning holds the encoder and J (set_to_zero); their gradients are
    # not computed (stop_gradient), which must leave the losses and every other gradient as
    # they are with both groups trained. Plain SGD at rate 1 makes each update the gradient.
    dataset = data.load_dataset(tiny_dataset)
    spec = ModelSpec(image_size=28, frame_dt=float(dataset.metadata["dt"]))
    order = windows.WindowOrder(10, 12, 4, 8, seed=0)
    batch = windows.gather_windows(jnp.asarray(dataset.images), jnp.asarray(order.batch(0)), 4)
    optimizer = optax.sgd(1.0)
    start = train_step.init_train_state(spec, optimizer, key=jax.random.key(0))
    gradients, metrics, costs = {}, {}, {}
    for held in (False, True):
        recipe = train_step.Recipe(hold_encoder=held, hold_dynamics=held)
        assert train_step.held_parameter_keys(recipe) & set(start.params) == ({"encoder", "inertia"} if held else set())
        step = jax.jit(train_step.make_train_step(spec, optimizer, recipe))
        costs[held] = step.lower(start, batch, jax.random.key(0)).cost_analysis()["flops"]
        state, metrics[held] = step(start, batch, jax.random.key(0))
        gradients[held] = jax.tree.map(lambda old, new: old - new, start.params, state.params)
    for name in train_step.LOSS_TERMS + ("total",):
        np.testing.assert_allclose(metrics[True][name], metrics[False][name], rtol=1e-6, err_msg=name)
    largest = max(float(jnp.abs(leaf).max()) for leaf in jax.tree.leaves(gradients[False]["decoder"]))
    chex.assert_trees_all_close(gradients[True]["decoder"], gradients[False]["decoder"], rtol=1e-4, atol=1e-6 * largest)
    peak = lambda tree: max(float(jnp.abs(leaf).max()) for leaf in jax.tree.leaves(tree))  # noqa: E731
    for name in ("encoder", "inertia"):
        assert peak(gradients[True][name]) == 0.0 and peak(gradients[False][name]) > 0.0, name
    assert np.isclose(
        metrics[True]["grad_norm"], float(optax.tree.norm(gradients[False]["decoder"])), rtol=1e-4
    )  # the trained parameters' gradient
    # The encoder's and the rollout's backward passes are gone from the program.
    assert costs[True] < 0.85 * costs[False], costs
