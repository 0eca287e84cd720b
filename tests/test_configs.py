"""experiments/configs: every config loads and validates; method configs compose over a base; custom bodies."""

import pathlib
import subprocess
import sys

import ml_collections
import numpy as np
import pytest
from absl import flags
from ml_collections import config_flags

from datagen import custom_body, generate
from experiments import datasets
from experiments.configs import cpu, default, leaky_decoder, lstm, methods, neural_ode, no_dyn, pose, quickstart, test
from so3jax import data, train


@pytest.mark.parametrize("name", [n for n in methods.BASE_CONFIGS if n != "cpu"])
def test_every_base_config_validates(name):
    train.validate_config(methods.base_config(name))


@pytest.mark.parametrize("preset", cpu.PRESETS)
def test_the_cpu_recipe_runs_on_each_dataset_and_its_methods_share_data_and_budget(preset):
    config = cpu.get_config(preset)
    train.validate_config(config)
    assert config.dataset.generation.preset == preset
    for method in (lstm, neural_ode, no_dyn):
        other = method.get_config(f"cpu/{preset}")
        train.validate_config(other)
        assert other.dataset.generation == config.dataset.generation
        assert other.training.num_steps == config.training.num_steps
        # The same images a step, whatever the window.
        assert (
            other.training.batch_size * other.training.seq_len == config.training.batch_size * config.training.seq_len
        )
    assert lstm.get_config(f"cpu/{preset}").model.dynamics == "lstm"
    assert leaky_decoder.get_config(f"cpu/{preset}").model.unpool_with_ground_truth_indices


def test_the_pose_first_default_has_the_rigid_body_round_and_the_quickstart_no_refit():
    # The quickstart's figures were measured without any refit: a round on its own would
    # still run (decoder_refit.steps = 0 with rigid_rounds > 0 is a round without the refit).
    spec = train.decoder_refit_spec_from_config(pose.get_config("nu_cube"))
    assert spec.steps == 12000 and spec.rigid_rounds == 4 and spec.rigid_stride == 4 and spec.encoder_steps == 3000
    assert spec.rigid_window == 100 and spec.rigid_start == "labels"  # one window a trajectory
    assert train.decoder_refit_spec_from_config(quickstart.get_config()) is None


def test_the_pose_first_default_fits_the_state_from_a_consensus_start_too():
    config = pose.get_config("nu_cube")
    assert tuple(config.model.initial_state_consensus_starts) == (0.5,) and config.model.initial_state_fit_steps == 10
    assert tuple(quickstart.get_config().model.initial_state_consensus_starts) == ()
    assert config.model.initial_state_pair_starts == 1 and quickstart.get_config().model.initial_state_pair_starts == 0
    assert config.model.initial_state_fit_rolls == 4 and quickstart.get_config().model.initial_state_fit_rolls == 1


def test_a_bad_base_or_dataset_is_named():
    with pytest.raises(ValueError, match="must be one of"):
        methods.base_config("nope")
    with pytest.raises(ValueError, match="cpu.py: the dataset after ':' must be one of"):
        methods.base_config("cpu/moon")


REPOSITORY = pathlib.Path(__file__).resolve().parents[1]
CUSTOM = "0.3,0.2,0.1,2.0,0.1;-0.2,0.1,0.05,1.0,0.08"


def _parse_command_line(config_file: str, *overrides: str) -> ml_collections.ConfigDict:
    # The parser experiments/run.py and datagen/generate.py use, on a fresh set of flags.
    argv = ["run", f"--config={REPOSITORY / config_file}", *overrides]
    flag_values = flags.FlagValues()
    holder = config_flags.DEFINE_config_file(
        "config", None, "", flag_values=flag_values, lock_config=True, sys_argv=argv
    )
    flag_values(argv)
    return holder.value


def test_the_command_line_sets_a_custom_body_in_a_training_config():
    config = _parse_command_line(
        "experiments/configs/nu_cube.py",
        "--config.dataset.generation.preset=custom",
        "--config.dataset.generation.body.half_extents=0.6,0.4,0.2",
        f"--config.dataset.generation.body.inclusions={CUSTOM}",
        "--config.dataset.generation.body.inertia_trace=2",
    )
    train.validate_config(config)
    body = config.dataset.generation.body
    assert body.half_extents == (0.6, 0.4, 0.2) and body.inclusions == CUSTOM and body.inertia_trace == 2.0
    request = generate.request_from_config(config.dataset.generation, out_dir="unused")
    parsed = custom_body.parse_body(request.body)
    assert parsed.half_extents == (0.6, 0.4, 0.2) and parsed.inertia_trace == 2.0
    assert [pair.position for pair in parsed.inclusions] == [(0.3, 0.2, 0.1), (-0.2, 0.1, 0.05)]
    # The tuple written as Python, or as repeated flags, parses the same.
    for spelling in (
        ["--config.body.half_extents=(0.6, 0.4, 0.2)"],
        [f"--config.body.half_extents={h}" for h in (0.6, 0.4, 0.2)],
    ):
        datagen_config = _parse_command_line("datagen/configs/default.py", "--config.preset=custom", *spelling)
        assert datagen_config.body.half_extents == (0.6, 0.4, 0.2)


def test_custom_bodies_get_their_own_dataset_directories():
    def path(**body):
        generation = default.get_config().dataset.generation
        generation.preset = "custom"
        generation.body.update(body)
        return default.dataset_path(generation)

    one = path(half_extents=(0.6, 0.4, 0.2), inclusions="0.3,0.2,0.1,2.0,0.1")
    assert one.startswith("data/custom-") and one.endswith("_mujoco_n1000_t100_s28_seed0")
    assert one == path(half_extents=(0.6, 0.4, 0.2), inclusions="0.3, 0.2, 0.1, 2, 0.1;")  # the same body
    others = [
        path(half_extents=(0.6, 0.4, 0.2), inclusions=CUSTOM),
        path(half_extents=(0.6, 0.4, 0.25), inclusions="0.3,0.2,0.1,2.0,0.1"),
        path(half_extents=(0.6, 0.4, 0.2), inclusions="0.3,0.2,0.1,2.0,0.1", inertia_trace=2.0),
        path(half_extents=(0.6, 0.4, 0.2), inclusions="0.3,0.2,0.1,2.5,0.1"),
        path(half_extents=(0.6, 0.4, 0.2)),
        path(half_extents=(0.6, 0.4, 0.2), inclusions="nonsense"),  # named, then refused by datagen
    ]
    assert len({one, *others}) == 1 + len(others)
    # The presets' directories are as before: no body in their names.
    assert (
        default.dataset_path(default.get_config().dataset.generation) == "data/uniform_cube_mujoco_n1000_t100_s28_seed0"
    )


def _tiny_custom_config(tmp_path: pathlib.Path, inclusions: str) -> ml_collections.ConfigDict:
    config = test.get_config()
    generation = config.dataset.generation
    generation.preset = "custom"
    generation.num_trajectories, generation.num_frames = 2, 5
    generation.body.half_extents = (0.6, 0.4, 0.2)
    generation.body.inclusions = inclusions
    config.dataset.path = str(tmp_path / "custom")
    return config


def test_a_training_config_generates_its_custom_dataset_and_never_reuses_another(tmp_path):
    config = _tiny_custom_config(tmp_path, CUSTOM)
    with pytest.warns(custom_body.FastSpinWarning, match="turn up to 0.462 rad"):  # a thin body
        path = datasets.ensure_dataset(config, show_progress=False)
    dataset = data.load_dataset(path)
    assert dataset.images.shape == (2, 5, 28, 28, 3) and dataset.metadata["custom_body"]["inclusions_string"] == CUSTOM
    expected = custom_body.parse_body(custom_body.BodyFields((0.6, 0.4, 0.2), CUSTOM)).preset()
    np.testing.assert_allclose(dataset.inverse_inertia, expected.inverse_inertia, rtol=1e-15)
    assert datasets.ensure_dataset(config, show_progress=False) == path  # the same body: reused
    other = _tiny_custom_config(tmp_path, "0.3,0.2,0.1,2.0,0.1")
    with pytest.raises(ValueError, match="has body inclusions '0.3,0.2,0.1,2.0,0.1;-0.2,.*body.inclusions gives"):
        datasets.ensure_dataset(other, show_progress=False)
    # Body fields with a preset's dataset on disk: refused, not a silent reuse of the preset's body.
    forgot_the_preset = _tiny_custom_config(tmp_path, CUSTOM)
    forgot_the_preset.dataset.generation.preset = "uniform_prism"
    forgot_the_preset.dataset.path = str(tmp_path / "uniform_prism")
    (tmp_path / "uniform_prism").mkdir()
    (tmp_path / "uniform_prism" / data.METADATA_FILE).write_text("{}")  # never read
    with pytest.raises(ValueError, match="config.dataset.generation.body.half_extents=.* only preset 'custom'"):
        datasets.ensure_dataset(forgot_the_preset, show_progress=False)


def test_experiments_run_refuses_a_bad_custom_body_before_any_work(tmp_path):
    command = [
        *(
            sys.executable,
            "-m",
            "experiments.run",
            "--config=experiments/configs/test.py",
            f"--workdir={tmp_path / 'w'}",
        ),
        "--config.dataset.generation.preset=custom",
        "--config.dataset.generation.body.half_extents=0.6,0.4,0.2",
        "--config.dataset.generation.body.inclusions=0.3,0.2,0.1,2.0,0.15",
        f"--config.dataset.path={tmp_path / 'data'}",
    ]
    result = subprocess.run(command, cwd=REPOSITORY, capture_output=True, text=True)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert "body.inclusions[0]: the spheres at +p and -p poke out of the box along z" in result.stderr
    assert not (tmp_path / "data").exists() and not (tmp_path / "w" / "checkpoints").exists()
