"""The custom preset of datagen.custom_body: its J against MuJoCo and closed forms, its parsing and its checks."""

import dataclasses
import math

import numpy as np
import pytest

from datagen import custom_body, scene, simulate
from datagen.configs import default as datagen_default
from so3jax import inertia as inertia_lib

# The two bodies of the command-line examples, and a cube with three pairs.
BODIES = {
    "one_pair": custom_body.BodyFields((0.6, 0.4, 0.2), "0.3,0.2,0.1,2.0,0.1"),
    "two_pairs": custom_body.BodyFields("0.6,0.4,0.2", "0.3,0.2,0.1,2.0,0.1;-0.2,0.1,0.05,1.0,0.08"),
    "three_pairs_heavier": custom_body.BodyFields(
        (0.5, 0.5, 0.5), ((0.3, 0.25, 0.1, 0.7, 0.08), (-0.15, 0.3, -0.3, 0.2, 0.1), (0.35, -0.1, 0.3, 1.5, 0.05)), 2.5
    ),
}


def test_a_uniform_custom_box_has_the_closed_form_inertia():
    a, b, c = 0.6, 0.4, 0.2
    preset = custom_body.parse_body(custom_body.BodyFields((a, b, c), "", 1.7)).preset()
    # A uniform box of mass m: J = m/3 diag(b^2 + c^2, a^2 + c^2, a^2 + b^2), so tr J = 2m/3 (a^2 + b^2 + c^2).
    mass = 1.7 * 3 / (2 * (a * a + b * b + c * c))
    expected = mass / 3 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(preset.inertia, expected, rtol=1e-13, atol=0)
    assert math.isclose(preset.body.matrix_mass, mass, rel_tol=1e-13) and preset.body.inclusions == ()
    assert preset.inertia_source == "mass distribution" and preset.name == "custom"


@pytest.mark.parametrize("name", BODIES)
def test_mujoco_compiles_the_same_inertia_mass_and_centre(name):
    fields = BODIES[name]
    preset = custom_body.parse_body(fields).preset()
    model = simulate.MujocoSimulator(scene.scene_xml(preset.body)).model(1e-3)
    np.testing.assert_allclose(simulate.mujoco_body_inertia(model), preset.inertia, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(model.body_ipos[1], 0.0, atol=1e-12)
    assert math.isclose(model.body_mass[1], preset.body.total_mass, rel_tol=1e-12)
    assert math.isclose(np.trace(preset.inertia), fields.inertia_trace, rel_tol=1e-12)
    np.testing.assert_allclose(preset.inertia @ preset.inverse_inertia, np.eye(3), atol=1e-12)
    inertia_lib.validate_inertia(preset.inertia, strict=True)
    # Inclusion masses stay in the ratio given, per unit matrix mass.
    given = custom_body.parse_inclusions(fields.inclusions)
    for pair, spec in zip(preset.body.inclusions, given, strict=True):
        assert math.isclose(pair.excess_mass / preset.body.matrix_mass, spec.excess_mass, rel_tol=1e-12)
        assert pair.position == spec.position and pair.radius == spec.radius


def test_the_nu_cube_written_as_custom_fields_is_the_nu_cube():
    # The preset's masses are per unit matrix mass too (0.5 and 0.25), scaled to the uniform cube's trace.
    fields = custom_body.BodyFields((0.5, 0.5, 0.5), "0.30,0.25,0.10,0.5,0.08;-0.15,0.30,-0.30,0.25,0.08")
    np.testing.assert_allclose(
        custom_body.parse_body(fields).preset().inertia, scene.get_preset("nu_cube").inertia, rtol=1e-13, atol=1e-15
    )


def test_mujoco_and_lie_poisson_agree_on_a_custom_body():
    preset = custom_body.parse_body(BODIES["two_pairs"]).preset()
    q0, pi0 = simulate.initial_conditions(3, 2, 50.0)
    runs = [
        simulate.make_simulator(name, preset).simulate(q0, pi0, dt=1e-3, num_frames=5) for name in simulate.SIMULATORS
    ]
    # RK4 on Omega (MuJoCo, J from the geoms) and on Pi (J from the formula) are the same map.
    np.testing.assert_allclose(runs[0].angular_momentum, runs[1].angular_momentum, rtol=0, atol=1e-11)
    # The orientations differ by RK4's error: this thin body's smallest moment, 0.07, makes |Omega| ~ 700 rad/s.
    np.testing.assert_allclose(runs[0].rotations, runs[1].rotations, rtol=0, atol=1e-4)


def test_the_defaults_are_the_unit_cube_with_the_uniform_cubes_trace():
    config = datagen_default.get_config()
    assert custom_body.BodyFields.from_mapping(config.body) == custom_body.BodyFields()
    assert custom_body.BodyFields.from_mapping(None) == custom_body.BodyFields()
    preset = custom_body.parse_body(custom_body.BodyFields()).preset()
    np.testing.assert_allclose(preset.inertia, scene.get_preset("uniform_cube").inertia, rtol=1e-14)
    assert config.body.inertia_trace == np.trace(scene.get_preset("uniform_cube").inertia)


def test_strings_and_parsed_forms_give_the_same_body_and_id():
    written = [
        custom_body.BodyFields("0.6,0.4,0.2", "0.3,0.2,0.1,2.0,0.1;-0.2,0.1,0.05,1,0.08", 1),
        custom_body.BodyFields(" (0.6, 0.4, 0.2) ", " 0.3, 0.2, 0.1, 2, 0.1 ; -0.2,0.1,0.05,1.0,0.08;", 1.0),
        custom_body.BodyFields((0.6, 0.4, 0.2), ((0.3, 0.2, 0.1, 2.0, 0.1), (-0.2, 0.1, 0.05, 1.0, 0.08))),
        custom_body.BodyFields(("0.6,0.4,0.2",), ["0.3,0.2,0.1,2.0,0.1", "-0.2,0.1,0.05,1.0,0.08"]),
    ]
    bodies = [custom_body.parse_body(fields) for fields in written]
    assert all(body == bodies[0] for body in bodies)
    assert bodies[0].half_extents == (0.6, 0.4, 0.2)
    assert bodies[0].inclusions[1] == scene.InclusionPair(1.0, (-0.2, 0.1, 0.05), 0.08)
    assert len({custom_body.body_id(fields) for fields in written}) == 1
    # The recorded string parses back to the same body.
    again = custom_body.BodyFields(bodies[0].half_extents, bodies[0].inclusions_string, bodies[0].inertia_trace)
    assert custom_body.parse_body(again) == bodies[0]
    other = custom_body.BodyFields("0.6,0.4,0.2", "0.3,0.2,0.1,2.0,0.1;-0.2,0.1,0.05,1.0,0.09")
    assert custom_body.body_id(other) != custom_body.body_id(written[0])


GOOD = dict(half_extents=(0.6, 0.4, 0.2), inclusions="0.3,0.2,0.1,2.0,0.1")


@pytest.mark.parametrize(
    ("fields", "problem"),
    [
        (dict(half_extents="0.6,0.4"), r"body.half_extents must be 3 positive finite numbers a,b,c, got '0.6,0.4'"),
        (dict(half_extents=(0.6, 0.0, 0.2)), r"body.half_extents must be 3 positive finite numbers"),
        (dict(half_extents=(0.6, math.inf, 0.2)), r"body.half_extents must be 3 positive finite numbers"),
        (dict(half_extents="0.6,0.4,big"), r"body.half_extents must be comma-separated numbers, got '0.6,0.4,big'"),
        (dict(half_extents=(True, 1, 1)), r"body.half_extents must be numbers"),
        (dict(inclusions="0.3,0.2,0.1,2.0"), r"body.inclusions\[0\] must be 5 numbers x,y,z,excess_mass,radius, got 4"),
        (dict(inclusions="0.3,0.2,0.1,2.0,0.1;0.1,0.1,0.1,1,0.05,7"), r"body.inclusions\[1\] must be 5 numbers"),
        (dict(inclusions="0.3,0.2,0.1,heavy,0.1"), r"body.inclusions\[0\] must be comma-separated numbers"),
        (dict(inclusions="0.3,0.2,0.1,0,0.1"), r"body.inclusions\[0\]: excess_mass must be a positive finite number"),
        (dict(inclusions="0.3,0.2,0.1,-1,0.1"), r"body.inclusions\[0\]: excess_mass must be a positive"),
        (dict(inclusions="0.3,0.2,0.1,1,0"), r"body.inclusions\[0\]: radius must be a positive finite number"),
        (dict(inclusions="0.3,nan,0.1,1,0.1"), r"body.inclusions\[0\]: the position x,y,z must be finite"),
        (dict(inclusions=42), r"body.inclusions must be a string"),
        (dict(inclusions="0.55,0.2,0.1,1,0.1"), r"body.inclusions\[0\]: the spheres at \+p and -p poke out of the box "
         r"along x: \|x\| \+ radius = 0.65 > half-extent 0.6"),
        (dict(inclusions="0.1,-0.35,0,1,0.1"), r"poke out of the box along y"),
        (dict(inclusions="0.1,0.1,0.15,1,0.1"), r"poke out of the box along z"),
        (dict(inclusions="0.05,0,0,1,0.1"), r"body.inclusions\[0\]: the spheres at \+p and -p overlap: \|p\| = 0.05"),
        (dict(inclusions="0.1,0,0,1,0.1"), r"the spheres at \+p and -p overlap"),  # touching
        (dict(inclusions="0.3,0.2,0,1,0.1;0.35,0.2,0,1,0.1"), r"body.inclusions\[0\] and \[1\] overlap: the sphere at "
         r"\+p of \[0\] and the one at \+p of \[1\]"),
        (dict(inclusions="0.3,0.2,0,1,0.1;-0.35,-0.2,0,1,0.1"), r"the sphere at \+p of \[0\] and the one at -p of \[1\]"),
        (dict(inertia_trace=0.0), r"body.inertia_trace must be a positive finite number, got 0.0"),
        (dict(inertia_trace=math.nan), r"body.inertia_trace must be a positive finite number"),
    ],
)  # fmt: skip
def test_each_bad_field_is_named(fields, problem):
    bad = custom_body.BodyFields(**{**GOOD, **fields})
    problems = custom_body.body_problems(bad)
    assert len(problems) == 1, problems
    with pytest.raises(ValueError, match=problem):
        custom_body.parse_body(bad)


def test_every_problem_is_reported_at_once_with_its_own_index():
    fields = custom_body.BodyFields((0.6, 0.4, 0.2), "1,2,3;0.55,0,0,1,0.1;0.3,0,0,1,0.1;-0.3,0,0,1,0.1", -1.0)
    problems = custom_body.body_problems(fields)
    assert problems[0].startswith("body.inclusions[0] must be 5 numbers")
    assert problems[1] == "body.inertia_trace must be a positive finite number, got -1.0"
    assert problems[2].startswith("body.inclusions[1]: the spheres at +p and -p poke out of the box along x")
    # Pair 2 at +p coincides with pair 3 at -p.
    assert problems[3].startswith(
        "body.inclusions[2] and [3] overlap: the sphere at +p of [2] and the one at -p of [3]"
    )
    assert len(problems) == 4


def test_a_non_physical_j_is_refused_and_called_a_bug(monkeypatch):
    # No real mass distribution gets here; a broken inertia formula would.
    monkeypatch.setattr(scene, "inertia_from_mass_distribution", lambda body: np.diag([1.0, 1.0, 3.0]))
    problems = custom_body.body_problems(custom_body.BodyFields(**GOOD))
    assert len(problems) == 1 and "triangle inequality" in problems[0] and "this is a bug" in problems[0]
    monkeypatch.setattr(scene, "inertia_from_mass_distribution", lambda body: np.diag([1.0, -1.0, 1.0]))
    (problem,) = custom_body.body_problems(custom_body.BodyFields(**GOOD))
    assert "not positive definite" in problem and "this is a bug" in problem


def test_other_presets_refuse_body_fields_that_were_set():
    for same_as_default in (custom_body.BodyFields(), custom_body.BodyFields("0.5,0.5,0.5", " ; ", 1)):
        assert custom_body.fields_differ_from_defaults(same_as_default) == []
        assert custom_body.resolve_preset("nu_prism", same_as_default) is scene.get_preset("nu_prism")
    problems = custom_body.fields_differ_from_defaults(custom_body.BodyFields((0.6, 0.4, 0.2), "x", 2.0))
    assert [problem.split("=")[0] for problem in problems] == [
        "body.half_extents",
        "body.inclusions",
        "body.inertia_trace",
    ]
    assert "only preset 'custom' reads body.*: set preset='custom'" in problems[0]
    with pytest.raises(ValueError, match="body.inclusions='0.3,0.2,0.1,2.0,0.1' is set, but only preset 'custom'"):
        custom_body.resolve_preset("uniform_cube", custom_body.BodyFields(inclusions="0.3,0.2,0.1,2.0,0.1"))
    with pytest.raises(ValueError, match="unknown preset 'sphere'; known presets: uniform_cube.*, custom"):
        custom_body.resolve_preset("sphere", custom_body.BodyFields())


def test_a_custom_body_fills_the_frame_like_the_presets():
    body = custom_body.parse_body(BODIES["two_pairs"]).rigid_body()
    cube = scene.get_preset("uniform_cube").body
    # The camera backs off with the circumradius: the same angular size as the cube's.
    assert math.isclose(
        body.circumradius / scene.camera_distance(body), cube.circumradius / scene.camera_distance(cube), rel_tol=1e-12
    )


def test_a_body_that_turns_faster_than_the_presets_is_flagged_with_the_trace_that_would_not():
    thin = custom_body.parse_body(BODIES["one_pair"]).preset()
    smallest = np.linalg.eigvalsh(thin.inertia)[0]
    message = custom_body.fast_spin_message(thin, angular_momentum_norm=50.0, dt=1e-3)
    assert f"up to {50e-3 / smallest:.3g} rad" in message  # 0.72 rad: J_min = 0.069 at tr J = 1
    # The fastest preset's body is the non-uniform cube: J_min = 0.2616, 0.191 rad a frame.
    nu_cube_turn = 50e-3 / np.linalg.eigvalsh(scene.get_preset("nu_cube").inertia)[0]
    assert math.isclose(custom_body.presets_largest_turn(), nu_cube_turn, rel_tol=1e-12)
    assert f"({nu_cube_turn:.3g} rad)" in message
    suggested = float(message.split("body.inertia_trace=")[1].split()[0])
    slower = custom_body.parse_body(dataclasses.replace(BODIES["one_pair"], inertia_trace=suggested * 1.001)).preset()
    assert custom_body.fast_spin_message(slower, angular_momentum_norm=50.0, dt=1e-3) is None
    # The same body at a quarter of the frame interval turns less than the presets do.
    assert custom_body.fast_spin_message(thin, angular_momentum_norm=50.0, dt=2.5e-4) is None
    for name in ("uniform_cube", "uniform_prism", "nu_cube", "nu_prism"):  # the physical presets: not flagged
        assert custom_body.fast_spin_message(scene.get_preset(name), angular_momentum_norm=50.0, dt=1e-3) is None
    config = datagen_default.get_config()
    assert (config.angular_momentum_norm, config.dt) == (
        custom_body.PRESETS_ANGULAR_MOMENTUM_NORM,
        custom_body.PRESETS_DT,
    )


def test_scaling_the_whole_layout_changes_neither_j_nor_the_frames_angular_size():
    small = custom_body.parse_body(BODIES["two_pairs"])
    double = custom_body.BodyFields("1.2,0.8,0.4", "0.6,0.4,0.2,2.0,0.2;-0.4,0.2,0.1,1.0,0.16")
    large = custom_body.parse_body(double)
    np.testing.assert_allclose(large.preset().inertia, small.preset().inertia, rtol=1e-12, atol=1e-15)
    bodies = [small.rigid_body(), large.rigid_body()]
    assert math.isclose(*(body.circumradius / scene.camera_distance(body) for body in bodies), rel_tol=1e-12)
    assert large.id != small.id  # written differently, so a dataset of its own
