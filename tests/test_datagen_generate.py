"""End to end: the command line, determinism across workers, validation and atomic writes."""

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from datagen import custom_body, generate, render, scene, simulate
from datagen.configs import tiny
from so3jax import data

REPOSITORY = Path(__file__).resolve().parents[1]
ARRAY_FILES = (data.IMAGES_FILE, data.ROTATIONS_FILE, data.ANGULAR_MOMENTUM_FILE)


def _request(out_dir, **overrides) -> generate.GenerationRequest:
    config = tiny.get_config()
    config.num_trajectories = 5
    config.num_frames = 6
    request = generate.request_from_config(config, out_dir=out_dir)
    return dataclasses.replace(request, **overrides)


def _leftovers(directory: Path) -> list[str]:
    return sorted(path.name for path in directory.iterdir() if ".partial-" in path.name or ".replaced-" in path.name)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("generated")
    return {
        workers: generate.generate_dataset(
            _request(root / f"workers{workers}", num_workers=workers), show_progress=False
        )
        for workers in (1, 2)
    }


def test_output_bytes_do_not_depend_on_the_worker_count(datasets):
    for name in ARRAY_FILES:
        assert (datasets[1] / name).read_bytes() == (datasets[2] / name).read_bytes(), name
    metadata = [json.loads((datasets[w] / data.METADATA_FILE).read_text()) for w in (1, 2)]
    assert metadata[0]["provenance"]["num_workers"] == 1 and metadata[1]["provenance"]["num_workers"] == 2
    for entry in metadata:
        del entry["provenance"]  # the command line, time and worker count, by design
    assert metadata[0] == metadata[1]


def test_the_dataset_round_trips_and_frames_show_the_stored_rotations(datasets):
    dataset = data.load_dataset(datasets[2])
    preset = scene.get_preset("uniform_prism")
    q0, pi0 = simulate.initial_conditions(0, 5, 50.0)
    expected = simulate.make_simulator("mujoco", preset).simulate(q0, pi0, dt=1e-3, num_frames=6)
    np.testing.assert_array_equal(dataset.rotations, expected.rotations)
    np.testing.assert_array_equal(dataset.angular_momentum, expected.angular_momentum)
    assert dataset.images.shape == (5, 6, 28, 28, 3)
    with render.FrameRenderer(scene.scene_xml(preset.body), 28) as renderer:
        for n, t in [(0, 0), (2, 5), (4, 3)]:
            np.testing.assert_array_equal(dataset.images[n, t], renderer.render(dataset.rotations[n, t]))
    assert not np.array_equal(dataset.images[0, 0], dataset.images[0, 5]), "the prism turns within 5 frames"


def test_metadata_records_what_made_the_dataset(datasets):
    dataset = data.load_dataset(datasets[1])
    metadata = dataset.metadata
    preset = scene.get_preset("uniform_prism")
    np.testing.assert_allclose(metadata["inverse_inertia"], preset.inverse_inertia, rtol=0)
    np.testing.assert_allclose(np.asarray(metadata["inertia"]) @ preset.inverse_inertia, np.eye(3), atol=1e-12)
    assert metadata["preset"] == "uniform_prism" and metadata["simulator"] == "mujoco"
    assert (metadata["num_trajectories"], metadata["num_frames"], metadata["image_size"]) == (5, 6, 28)
    assert metadata["seed"] == 0 and metadata["dt"] == 1e-3 and metadata["angular_momentum_norm"] == 50.0
    assert metadata["renderer"]["mujoco_gl"] and metadata["camera"]["fovy_degrees"] == scene.CAMERA_FOVY_DEGREES
    recomputed = simulate.invariant_drift(
        simulate.Trajectories(dataset.rotations, dataset.angular_momentum), dataset.inverse_inertia
    )
    assert metadata["invariant_drift"] == recomputed
    assert 0 < recomputed["max_relative_energy_drift"] < 1e-7


def test_the_command_line_takes_overrides_and_refuses_bad_input(tmp_path):
    command = [sys.executable, "-m", "datagen.generate", "--config=datagen/configs/tiny.py"]
    good = tmp_path / "cli"
    overrides = ["--config.num_trajectories=3", "--config.image_size=32", "--config.preset=nu_cube"]
    result = subprocess.run([*command, f"--out_dir={good}", *overrides], cwd=REPOSITORY, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    dataset = data.load_dataset(good)
    assert dataset.images.shape == (3, 8, 32, 32, 3) and dataset.metadata["preset"] == "nu_cube"
    assert "--config.image_size=32" in dataset.metadata["provenance"]["command"]
    bad = tmp_path / "bad"
    result = subprocess.run(
        [*command, f"--out_dir={bad}", "--config.num_trajectories=0", "--config.image_size=8"],
        cwd=REPOSITORY,
        capture_output=True,
        text=True,
    )
    assert result.returncode != 0
    assert "num_trajectories must be an int >= 1" in result.stderr and "image_size must be" in result.stderr
    assert not bad.exists() and _leftovers(tmp_path) == []


@pytest.mark.parametrize(
    ("overrides", "problem"),
    [
        ({"preset": "sphere"}, "unknown preset 'sphere'"),
        ({"simulator": "bullet"}, "unknown simulator 'bullet'"),
        ({"num_trajectories": 0}, "num_trajectories must be an int >= 1"),
        ({"num_frames": 1}, "num_frames must be an int >= 2"),
        ({"dt": -1e-3}, "dt must be a positive finite number"),
        ({"image_size": 8}, "image_size must be an int in \\[16, 1024\\]"),
        ({"preset": "paper_nu_cube", "simulator": "lie_poisson"}, "not positive definite"),
        ({"preset": "paper_nu_prism", "simulator": "mujoco"}, "MuJoCo's compiler refuses"),
        (
            {"preset": "custom", "body": custom_body.BodyFields((0.6, 0.4, 0.2), "0.3,0.2,0.15,1,0.1")},
            "body.inclusions\\[0\\]: the spheres at \\+p and -p poke out of the box along z",
        ),
        (
            {"preset": "nu_cube", "body": custom_body.BodyFields(half_extents=(0.6, 0.4, 0.2))},
            "body.half_extents=\\(0.6, 0.4, 0.2\\) is set, but only preset 'custom' reads body",
        ),
        ({"preset": "cylinder"}, "unknown preset 'cylinder'; known presets: .*nu_prism, .*custom"),
    ],
)
def test_bad_requests_fail_before_any_work(tmp_path, overrides, problem):
    out_dir = tmp_path / "dataset"
    with pytest.raises(ValueError, match=problem):
        generate.generate_dataset(_request(out_dir, **overrides), show_progress=False)
    assert not out_dir.exists() and list(tmp_path.iterdir()) == []


def test_an_out_dir_that_is_not_a_dataset_is_left_alone(tmp_path):
    out_dir = tmp_path / "notes"
    out_dir.mkdir()
    (out_dir / "thesis.tex").write_text("precious")
    # Names the file whose absence makes it no dataset, and what to do.
    message = r"exists and is not empty \(thesis.tex\) but has no metadata.json, so it is not a dataset; .*remove it"
    with pytest.raises(ValueError, match=message):
        generate.generate_dataset(_request(out_dir), show_progress=False)
    assert [path.name for path in out_dir.iterdir()] == ["thesis.tex"]
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="exists and is not a directory"):
        generate.generate_dataset(_request(tmp_path / "file"), show_progress=False)


def test_an_existing_dataset_is_replaced_only_when_asked(tmp_path):
    out_dir = tmp_path / "dataset"
    generate.generate_dataset(_request(out_dir, num_trajectories=2), show_progress=False)
    with pytest.raises(ValueError, match="already holds a dataset; pass --overwrite"):
        generate.generate_dataset(_request(out_dir, num_trajectories=3), show_progress=False)
    assert data.load_dataset(out_dir).metadata["num_trajectories"] == 2
    generate.generate_dataset(_request(out_dir, num_trajectories=3, overwrite=True), show_progress=False)
    assert data.load_dataset(out_dir).metadata["num_trajectories"] == 3
    assert _leftovers(tmp_path) == []


def test_an_interrupted_run_leaves_no_dataset(tmp_path, monkeypatch):
    def fail_midway(self, rotations, *, out=None):
        raise KeyboardInterrupt  # what Ctrl-C raises while frames are being rendered

    monkeypatch.setattr(render.FrameRenderer, "render_many", fail_midway)
    out_dir = tmp_path / "dataset"
    with pytest.raises(KeyboardInterrupt):
        generate.generate_dataset(_request(out_dir, num_workers=1), show_progress=False)
    assert not out_dir.exists() and list(tmp_path.iterdir()) == []


def test_a_failing_worker_is_reported_and_cleaned_up(tmp_path):
    out_dir = tmp_path / "dataset"
    request = _request(out_dir, num_workers=2)
    plan = generate.plan_generation(request)
    broken = dataclasses.replace(plan, scene_xml=plan.scene_xml.replace('name="camera"', 'name="elsewhere"'))
    with pytest.raises(RuntimeError, match="render worker failed"):
        generate.write_planned_dataset(broken, show_progress=False)
    assert not out_dir.exists() and _leftovers(tmp_path) == []


CUSTOM_FLAGS = ["--config.body.half_extents=0.6,0.4,0.2", "--config.body.inclusions=0.3,0.2,0.1,2.0,0.1"]


def test_the_command_line_makes_a_custom_body_dataset(tmp_path):
    out_dir = tmp_path / "custom"
    command = [
        *(sys.executable, "-m", "datagen.generate", "--config=datagen/configs/default.py", "--config.preset=custom"),
        *CUSTOM_FLAGS,
        *("--config.num_trajectories=2", "--config.num_frames=5", "--config.num_workers=1", f"--out_dir={out_dir}"),
    ]
    result = subprocess.run(command, cwd=REPOSITORY, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "FastSpinWarning: the custom body's smallest principal moment" in result.stderr  # a thin body
    dataset = data.load_dataset(out_dir)
    assert dataset.images.shape == (2, 5, 28, 28, 3)
    fields = custom_body.BodyFields((0.6, 0.4, 0.2), "0.3,0.2,0.1,2.0,0.1")
    preset = custom_body.parse_body(fields).preset()
    metadata = dataset.metadata
    assert metadata["preset"] == "custom" and metadata["inertia_source"] == "mass distribution"
    assert metadata["half_extents"] == [0.6, 0.4, 0.2] and metadata["shape"] == "box"
    assert metadata["custom_body"] == {
        "half_extents": [0.6, 0.4, 0.2],
        "inclusions": [{"position": [0.3, 0.2, 0.1], "excess_mass_per_matrix_mass": 2.0, "radius": 0.1}],
        "inclusions_string": "0.3,0.2,0.1,2.0,0.1",
        "inertia_trace": 1.0,
        "id": custom_body.body_id(fields),
    }
    assert custom_body.body_id(fields) in metadata["description"]
    np.testing.assert_allclose(metadata["inertia"], preset.inertia, rtol=1e-15)
    assert math.isclose(np.trace(metadata["inertia"]), 1.0, rel_tol=1e-12)
    pairs = metadata["mass_distribution"]["inclusion_pairs"]
    assert math.isclose(pairs[0]["excess_mass"], 2.0 * metadata["mass_distribution"]["matrix_mass"], rel_tol=1e-12)
    # The arrays are those of the custom body: MuJoCo's physics from its geoms, its frames.
    q0, pi0 = simulate.initial_conditions(0, 2, 50.0)
    expected = simulate.make_simulator("mujoco", preset).simulate(q0, pi0, dt=1e-3, num_frames=5)
    np.testing.assert_array_equal(dataset.rotations, expected.rotations)
    np.testing.assert_array_equal(dataset.angular_momentum, expected.angular_momentum)
    with render.FrameRenderer(scene.scene_xml(preset.body), 28) as renderer:
        np.testing.assert_array_equal(dataset.images[1, 4], renderer.render(dataset.rotations[1, 4]))
    with render.FrameRenderer(scene.scene_xml(scene.get_preset("uniform_cube").body), 28) as renderer:
        assert not np.array_equal(dataset.images[1, 4], renderer.render(dataset.rotations[1, 4])), "not the cube"


def test_the_command_line_refuses_a_bad_custom_body_without_a_traceback(tmp_path):
    out_dir = tmp_path / "custom"
    command = [
        *(sys.executable, "-m", "datagen.generate", "--config=datagen/configs/tiny.py", "--config.preset=custom"),
        "--config.body.half_extents=0.6,0.4",
        "--config.body.inclusions=0.3,0.2,0.1,2.0;0.1,0.1,0.1,1,-0.1",
        f"--out_dir={out_dir}",
    ]
    result = subprocess.run(command, cwd=REPOSITORY, capture_output=True, text=True)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert lines[-3:] == [
        "  body.half_extents must be 3 positive finite numbers a,b,c, got (0.6, 0.4)",
        "  body.inclusions[0] must be 5 numbers x,y,z,excess_mass,radius, got 4: '0.3,0.2,0.1,2.0'",
        "  body.inclusions[1]: radius must be a positive finite number, got -0.1",
    ]
    assert not out_dir.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("size", [16, 20, 28, 30, 32, 34])
def test_the_image_sizes_said_to_suit_a_decoder_are_those_its_model_builds_at(size):
    import jax

    from so3jax import model, networks

    for kind in networks.DECODER_KINDS:
        spec = model.ModelSpec(image_size=size, decoder_kind=kind, frame_dt=1.0)
        try:
            variables = jax.eval_shape(lambda spec=spec: model.init_variables(spec, key=jax.random.key(0)))
            images = jax.eval_shape(
                lambda v, spec=spec: model.decode(spec, v, jax.numpy.tile(jax.numpy.eye(3), (2, 1, 1))), variables
            )
            builds = images[0].shape[-3:] == (size, size, 3)
        except ValueError:
            builds = False
        assert builds == (networks.image_size_problem(size, kind) is None), (size, kind)
