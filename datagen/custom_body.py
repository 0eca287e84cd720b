r"""The ``custom`` preset: a box and its inclusion pairs given as config fields.

    python -m datagen.generate --config=datagen/configs/default.py --config.preset=custom \
        --config.body.half_extents=0.6,0.4,0.2 --config.body.inclusions='0.3,0.2,0.1,2.0,0.1' --out_dir=DIR

The fields, ``config.body`` (datagen/configs/default.py; `BodyFields` here):

* ``half_extents``: ``(a, b, c)``, the box's half side lengths along body x, y, z. A
  tuple, or the string ``"a,b,c"``; ``--config.body.half_extents=0.6,0.4,0.2`` and
  ``--config.body.half_extents='(0.6, 0.4, 0.2)'`` both give the tuple.
* ``inclusions``: point-symmetric pairs of dense spheres, ``"x,y,z,excess_mass,radius"``
  each, ``";"`` between pairs; ``""`` is a uniform box. Each pair is a sphere at ``+p``
  and one at ``-p`` (body frame). ``excess_mass`` is each sphere's mass beyond the
  matrix material it displaces, per unit matrix mass (2.0: twice the whole box's).
* ``inertia_trace``: every mass, matrix and inclusions alike, is finally scaled so that
  ``tr J`` equals it. The default, 1.0, is the uniform cube's, so at ``|Pi0| = 50`` a
  compact custom body spins about as fast as the presets' bodies; a thin one faster
  (`FastSpinWarning`, below).

This is how the ``nu_cube`` and ``nu_prism`` presets are built (`datagen.scene`), and
``J`` is `datagen.scene.inertia_from_mass_distribution` (``inertia_source`` "mass
distribution"); MuJoCo computes the same ``J`` from the geoms, which
`datagen.generate.plan_generation` checks. The camera backs off with the box's
circumradius, so only the box's proportions show in the frames, and as the masses are
scaled to a fixed trace, scaling the half-extents and the inclusions' positions and
radii together changes nothing.

`body_problems` checks the fields before any work, one line a problem naming the
field: three positive finite half-extents; five numbers an inclusion with positive
mass and radius; every sphere entirely inside the box; the two spheres of a pair apart
(``|p| > r``) and no sphere overlapping one of another pair (``+p_i`` or ``-p_i``
against ``+p_j`` and ``-p_j``); and ``J`` physical (positive definite, triangle
inequality), which every real mass distribution is, so that line would mean a bug.
A body that turns further a frame than any preset's body in its dataset (0.19 rad,
`presets_largest_turn`; a small principal moment makes ``|Omega|`` reach
``|Pi0| / J_min`` whatever ``tr J``) is generated with a `FastSpinWarning` naming the
``inertia_trace`` that would slow it to that pace.
The other presets ignore nothing silently: body fields away from their defaults are
refused unless the preset is ``custom``.
"""

import dataclasses
import functools
import hashlib
import json
import math
import numbers
from collections.abc import Mapping, Sequence

import numpy as np

from datagen import scene
from so3jax import inertia as inertia_lib

PRESET_NAME = "custom"
# The defaults of datagen/configs/default.py: the unit cube with no inclusions, whose
# J = I/3 has the uniform cube's trace.
DEFAULT_HALF_EXTENTS = (0.5, 0.5, 0.5)
DEFAULT_INCLUSIONS = ""
DEFAULT_INERTIA_TRACE = 1.0
_FIELD = "body"  # the config section, for messages
PRESET_NAMES = (*scene.PRESETS, PRESET_NAME)


class FastSpinWarning(UserWarning):
    """A custom body that turns further a frame than the presets' bodies in their datasets."""


@dataclasses.dataclass(frozen=True)
class BodyFields:
    """The ``config.body`` fields as given, not yet checked (see the module docstring).

    Attributes:
      half_extents: ``(a, b, c)`` or ``"a,b,c"``.
      inclusions: ``"x,y,z,excess_mass,radius;..."`` or a sequence of 5-number sequences.
      inertia_trace: target ``tr J``.
    """

    half_extents: str | Sequence[float] = DEFAULT_HALF_EXTENTS
    inclusions: str | Sequence[Sequence[float]] = DEFAULT_INCLUSIONS
    inertia_trace: float = DEFAULT_INERTIA_TRACE

    @classmethod
    def from_mapping(cls, body: Mapping | None) -> "BodyFields":
        """The fields of a ``config.body`` section; missing ones (an older config) take their defaults.

        Args:
          body: a ConfigDict or dict with any of the three fields, or None.

        Returns:
          The `BodyFields`.
        """
        if body is None:
            return cls()
        names = [field.name for field in dataclasses.fields(cls)]
        return cls(**{name: body[name] for name in names if name in body})


@dataclasses.dataclass(frozen=True)
class CustomBody:
    """Checked, canonical body fields: floats, inclusion masses per unit matrix mass.

    Attributes:
      half_extents: ``(a, b, c)``.
      inclusions: pairs with ``excess_mass`` per unit matrix mass.
      inertia_trace: target ``tr J``.
    """

    half_extents: tuple[float, float, float]
    inclusions: tuple[scene.InclusionPair, ...]
    inertia_trace: float

    @property
    def inclusions_string(self) -> str:
        """The inclusions as ``--config.body.inclusions`` takes them."""
        return ";".join(
            ",".join(repr(v) for v in (*pair.position, pair.excess_mass, pair.radius)) for pair in self.inclusions
        )

    def as_dict(self) -> dict:
        """JSON-ready fields, as recorded in a dataset's metadata.

        Returns:
          ``half_extents``, ``inclusions`` (position, excess mass per unit matrix mass,
          radius), the same as a command-line string, ``inertia_trace`` and ``id``.
        """
        return {
            "half_extents": list(self.half_extents),
            "inclusions": [
                {"position": list(p.position), "excess_mass_per_matrix_mass": p.excess_mass, "radius": p.radius}
                for p in self.inclusions
            ],
            "inclusions_string": self.inclusions_string,
            "inertia_trace": self.inertia_trace,
            "id": self.id,
        }

    @property
    def id(self) -> str:
        """A short stable hash of the fields: equal bodies, however written, share it."""
        canonical = {
            "half_extents": list(self.half_extents),
            "inclusions": [[*p.position, p.excess_mass, p.radius] for p in self.inclusions],
            "inertia_trace": self.inertia_trace,
        }
        return _short_hash(canonical)

    def rigid_body(self) -> scene.RigidBody:
        """The body: matrix mass 1, the inclusions' masses as given, then scaled to ``inertia_trace``.

        Returns:
          The scaled `datagen.scene.RigidBody`.
        """
        body = scene.RigidBody("box", self.half_extents, matrix_mass=1.0, inclusions=self.inclusions)
        return scene.scaled_to_trace(body, self.inertia_trace)

    def preset(self) -> scene.Preset:
        """The ``custom`` `datagen.scene.Preset`, ``J`` from the mass distribution.

        Returns:
          The preset.
        """
        body = self.rigid_body()
        inverse = np.linalg.inv(scene.inertia_from_mass_distribution(body))
        a, b, c = self.half_extents
        count = len(self.inclusions)
        description = (
            f"custom box, half-extents ({a:g}, {b:g}, {c:g}), {count} inclusion pair{'s' * (count != 1)}, "
            f"tr J = {self.inertia_trace:g} (body {self.id})"
        )
        return scene.Preset(PRESET_NAME, body, 0.5 * (inverse + inverse.T), "mass distribution", description)


def _short_hash(value) -> str:
    text = json.dumps(value, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:8]


def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _numbers(value, what: str) -> tuple[float, ...]:
    # "a,b,c" (brackets and spaces allowed) or a sequence of real numbers.
    if isinstance(value, Sequence) and not isinstance(value, str) and len(value) == 1 and isinstance(value[0], str):
        value = value[0]  # ml_collections' tuple parser wraps a string it cannot evaluate
    if isinstance(value, str):
        pieces = value.strip().strip("()[]").split(",")
        try:
            return tuple(float(piece) for piece in pieces)
        except ValueError:
            raise ValueError(f"{what} must be comma-separated numbers, got {value!r}") from None
    if isinstance(value, Sequence) and all(_is_number(v) for v in value):
        return tuple(float(v) for v in value)
    raise ValueError(f"{what} must be numbers, got {value!r}")


def parse_half_extents(value: str | Sequence[float]) -> tuple[float, float, float]:
    """``config.body.half_extents`` as three floats.

    Args:
      value: ``(a, b, c)`` or ``"a,b,c"``.

    Returns:
      ``(a, b, c)``.

    Raises:
      ValueError: not three positive finite numbers; the message names the field.
    """
    what = f"{_FIELD}.half_extents"
    try:
        extents = _numbers(value, what)
    except ValueError as error:
        raise ValueError(f"{error}; it must be 3 positive finite numbers a,b,c") from None
    if len(extents) != 3 or not all(math.isfinite(h) and h > 0 for h in extents):
        raise ValueError(f"{what} must be 3 positive finite numbers a,b,c, got {value!r}")
    return extents


def _indexed_inclusions(value) -> tuple[dict[int, scene.InclusionPair], list[str]]:
    # The well-formed pairs by their index in the field, and a line for each malformed one.
    if isinstance(value, str):
        entries = [entry for entry in value.split(";") if entry.strip()]
    elif isinstance(value, Sequence):
        entries = list(value)
    else:
        return {}, [f"{_FIELD}.inclusions must be a string 'x,y,z,excess_mass,radius;...', got {value!r}"]
    pairs, problems = {}, []
    for index, entry in enumerate(entries):
        what = f"{_FIELD}.inclusions[{index}]"
        try:
            numbers_ = _numbers(entry, what)
        except ValueError as error:
            problems.append(f"{error}; each inclusion is x,y,z,excess_mass,radius")
            continue
        if len(numbers_) != 5:
            problems.append(f"{what} must be 5 numbers x,y,z,excess_mass,radius, got {len(numbers_)}: {entry!r}")
            continue
        *position, mass, radius = numbers_
        entry_problems = []
        if not all(math.isfinite(v) for v in position):
            entry_problems.append(f"{what}: the position x,y,z must be finite, got {tuple(position)!r}")
        if not (math.isfinite(mass) and mass > 0):
            entry_problems.append(f"{what}: excess_mass must be a positive finite number, got {mass!r}")
        if not (math.isfinite(radius) and radius > 0):
            entry_problems.append(f"{what}: radius must be a positive finite number, got {radius!r}")
        if entry_problems:
            problems += entry_problems
        else:
            pairs[index] = scene.InclusionPair(excess_mass=mass, position=tuple(position), radius=radius)
    return pairs, problems


def parse_inclusions(value: str | Sequence[Sequence[float]]) -> tuple[scene.InclusionPair, ...]:
    """``config.body.inclusions`` as pairs, each number checked (not yet the geometry).

    Args:
      value: ``"x,y,z,excess_mass,radius;..."`` (``""``: none), or a sequence of
        5-number sequences.

    Returns:
      The pairs, excess masses per unit matrix mass.

    Raises:
      ValueError: one line a malformed inclusion, naming it.
    """
    pairs, problems = _indexed_inclusions(value)
    if problems:
        raise ValueError("\n".join(problems))
    return tuple(pairs.values())


def _geometry_problems(half_extents: tuple[float, float, float], pairs: dict[int, scene.InclusionPair]) -> list[str]:
    problems = []
    for index, pair in pairs.items():
        what = f"{_FIELD}.inclusions[{index}]"
        p, r = np.asarray(pair.position), pair.radius
        for axis, (coordinate, half) in enumerate(zip(p, half_extents, strict=True)):
            if abs(coordinate) + r > half:
                problems.append(
                    f"{what}: the spheres at +p and -p poke out of the box along {'xyz'[axis]}: "
                    f"|{'xyz'[axis]}| + radius = {abs(coordinate) + r:g} > half-extent {half:g}"
                )
        if not np.linalg.norm(p) > r:
            problems.append(
                f"{what}: the spheres at +p and -p overlap: |p| = {np.linalg.norm(p):g} must exceed the radius {r:g}"
            )
    for i, first in pairs.items():
        for j, second in pairs.items():
            if j <= i:
                continue
            reach = first.radius + second.radius
            for sign, label in ((1.0, "+p"), (-1.0, "-p")):
                distance = np.linalg.norm(np.asarray(first.position) - sign * np.asarray(second.position))
                if not distance > reach:
                    problems.append(
                        f"{_FIELD}.inclusions[{i}] and [{j}] overlap: the sphere at +p of [{i}] and the one at {label} of "
                        f"[{j}] are {distance:g} apart, less than their radii's sum {reach:g}"
                    )
    return problems


def body_problems(fields: BodyFields) -> list[str]:
    """Every problem of the body fields, one line each naming the field; empty when they are good.

    Args:
      fields: the fields as given.

    Returns:
      The problems.
    """
    problems = []
    try:
        half_extents = parse_half_extents(fields.half_extents)
    except ValueError as error:
        problems.append(str(error))
        half_extents = None
    pairs, inclusion_problems = _indexed_inclusions(fields.inclusions)
    problems += inclusion_problems
    trace = fields.inertia_trace
    if not (_is_number(trace) and math.isfinite(trace) and trace > 0):
        problems.append(f"{_FIELD}.inertia_trace must be a positive finite number, got {trace!r}")
    if half_extents is not None:
        problems += _geometry_problems(half_extents, pairs)
    if problems:
        return problems
    body = CustomBody(half_extents, tuple(pairs.values()), float(trace)).rigid_body()
    try:
        inertia_lib.validate_inertia(
            scene.inertia_from_mass_distribution(body), name="the custom body's inertia tensor J", strict=True
        )
    except ValueError as error:
        problems.append(f"{error} (every real mass distribution has a physical J: this is a bug in datagen.scene)")
    return problems


def parse_body(fields: BodyFields) -> CustomBody:
    """The checked, canonical body.

    Args:
      fields: the fields as given.

    Returns:
      The `CustomBody`.

    Raises:
      ValueError: every problem of `body_problems`, one a line.
    """
    problems = body_problems(fields)
    if problems:
        raise ValueError("invalid custom body:\n  " + "\n  ".join(problems))
    return CustomBody(
        parse_half_extents(fields.half_extents), parse_inclusions(fields.inclusions), float(fields.inertia_trace)
    )


def body_id(fields: BodyFields) -> str:
    """A short stable hash of the body fields, for a dataset directory name.

    Equal bodies share it however they are written (``"0.6,0.4,0.2"`` or
    ``(0.6, 0.4, 0.2)``, ``1`` or ``1.0``); fields that do not parse hash as written, so
    that naming a directory never fails (`parse_body` refuses them later, with reasons).

    Args:
      fields: the fields as given.

    Returns:
      Eight hexadecimal digits.
    """
    try:
        return parse_body(fields).id
    except ValueError:
        return _short_hash(repr(dataclasses.astuple(fields)))


def fields_differ_from_defaults(fields: BodyFields) -> list[str]:
    """The body fields set away from their defaults, which only preset ``custom`` reads.

    Args:
      fields: the fields as given.

    Returns:
      One message a field that was set.
    """
    default = BodyFields()
    set_fields = []
    try:
        extents_set = parse_half_extents(fields.half_extents) != default.half_extents
    except ValueError:
        extents_set = True
    if extents_set:
        set_fields.append(("half_extents", fields.half_extents))
    if _indexed_inclusions(fields.inclusions) != ({}, []):
        set_fields.append(("inclusions", fields.inclusions))
    if fields.inertia_trace != default.inertia_trace:
        set_fields.append(("inertia_trace", fields.inertia_trace))
    return [
        f"{_FIELD}.{name}={value!r} is set, but only preset '{PRESET_NAME}' reads {_FIELD}.*: "
        f"set preset='{PRESET_NAME}' or leave {_FIELD}.{name} at its default {getattr(default, name)!r}"
        for name, value in set_fields
    ]


def resolve_preset(name: str, fields: BodyFields) -> scene.Preset:
    """The preset called ``name``: `datagen.scene.get_preset`, or the custom body of ``fields``.

    Args:
      name: a name of `datagen.scene.PRESETS`, or ``"custom"``.
      fields: the body fields (only ``"custom"`` reads them).

    Returns:
      The `datagen.scene.Preset`.

    Raises:
      ValueError: unknown name, bad body fields, or body fields set for another preset.
    """
    if name == PRESET_NAME:
        return parse_body(fields).preset()
    if name not in scene.PRESETS:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESET_NAMES)}")
    problems = fields_differ_from_defaults(fields)
    if problems:
        raise ValueError("\n".join(problems))
    return scene.get_preset(name)


# The pace the presets' datasets were made at: datagen/configs/default.py's |Pi0| and dt.
PRESETS_ANGULAR_MOMENTUM_NORM = 50.0
PRESETS_DT = 1e-3


@functools.cache
def presets_largest_turn() -> float:
    """The most any physical preset's body turns in a frame at ``|Pi0| = 50``, ``dt = 1e-3``.

    Returns:
      ``|Pi0| dt / J_min`` of the fastest one (the non-uniform cube, 0.19 rad), in radians.
    """
    smallest = min(
        float(np.linalg.eigvalsh(preset.inertia)[0])
        for preset in scene.PRESETS.values()
        if preset.inertia_source == "mass distribution"
    )
    return PRESETS_ANGULAR_MOMENTUM_NORM * PRESETS_DT / smallest


def fast_spin_message(preset: scene.Preset, *, angular_momentum_norm: float, dt: float) -> str | None:
    """A warning when the body turns further a frame than the presets' bodies in their datasets.

    A fixed ``tr J`` does not fix the speed: a thin box or a flat mass layout has a small
    principal moment ``J_min``, and ``|Omega|`` reaches ``|Pi0| / J_min``.

    Args:
      preset: the custom preset.
      angular_momentum_norm: ``|Pi0|``.
      dt: time between frames.

    Returns:
      The message, naming the ``inertia_trace`` that would slow it to the presets' pace
      (`presets_largest_turn`); None when it turns no further than that.
    """
    smallest = float(np.linalg.eigvalsh(preset.inertia)[0])
    turn = angular_momentum_norm * dt / smallest
    limit = presets_largest_turn()
    if turn <= limit:
        return None
    trace = float(np.trace(preset.inertia))
    return (
        f"the custom body's smallest principal moment, {smallest:.4g}, lets it turn up to {turn:.3g} rad "
        f"({math.degrees(turn):.0f} degrees) a frame at |Pi0| = {angular_momentum_norm:g} and dt = {dt:g}, further "
        f"than any preset's body at |Pi0| = {PRESETS_ANGULAR_MOMENTUM_NORM:g} and dt = {PRESETS_DT:g} ({limit:.3g} rad); "
        f"the frames may not resolve it and RK4 drifts more (metadata.json, invariant_drift). "
        f"{_FIELD}.inertia_trace={trace * turn / limit:.4g} slows it to {limit:.3g} rad a frame"
    )
