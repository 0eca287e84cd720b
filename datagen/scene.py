"""The bodies of the four datasets, their inertia tensors, presets, and their MJCF scene.

(The ``custom`` preset, a body from config fields, is built from these in `datagen.custom_body`.)

Frames and conventions (the same as `so3jax.so3`):

* The body frame has its origin at the centre of mass, which is the box's geometric
  centre, and its axes along the box's edges; ``half_extents`` are along body x, y, z.
* ``R`` maps body to world coordinates; its columns are the body axes in the world.
* The world frame is the camera's frame: image right is world +x, image up is world +y,
  and the camera sits on the +z axis looking down -z at the body's centre. A rotation
  about world z therefore rolls the image about its centre (counter-clockwise for a
  positive angle), and the face with outward body normal ``n`` faces the camera
  exactly when ``R n = +z``.

Shape and mass: a box of uniform "matrix" material plus point-symmetric pairs of dense
spherical inclusions at ``+p`` and ``-p``. Pairs keep the centre of mass at the centre
while off-axis positions make ``J`` non-diagonal in the body axes. An inclusion's mass
is its excess over the matrix it displaces, so masses superpose exactly::

    J = m/3 diag(b^2 + c^2, a^2 + c^2, a^2 + b^2)
        + sum_pairs 2 m_i (|p_i|^2 I - p_i p_i^T + 2/5 r_i^2 I)

The uniform bodies are sized from their target inertia: a uniform box of mass
``m = 2 tr(J)`` with half-extents ``a^2 = 3 (J_yy + J_zz - J_xx) / (2m)`` (and cyclic)
has exactly that ``J`` and a circumradius of ``sqrt(3)/2``, the unit cube's, so the cube
and the prism look the same size in the frame.
"""

import dataclasses
import math

import numpy as np

# Saturated, pairwise distinct colours; opposite faces get complementary ones. Keys are
# the outward normals in the body frame.
FACE_COLOURS: dict[str, tuple[float, float, float]] = {
    "+x": (1.0, 0.0, 0.0),  # red
    "-x": (0.0, 1.0, 1.0),  # cyan
    "+y": (0.0, 1.0, 0.0),  # green
    "-y": (1.0, 0.0, 1.0),  # magenta
    "+z": (0.0, 0.0, 1.0),  # blue
    "-z": (1.0, 1.0, 0.0),  # yellow
}
FACE_NORMALS: dict[str, tuple[int, int, int]] = {
    "+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1),
}  # fmt: skip
CAMERA_FOVY_DEGREES = 30.0
# Headroom between the body's circumscribed sphere and the edge of the view.
_FRAME_MARGIN = 1.08


@dataclasses.dataclass(frozen=True)
class InclusionPair:
    """Two equal dense spheres at ``+position`` and ``-position`` (body frame).

    Attributes:
      excess_mass: mass of each sphere beyond the matrix material it displaces.
      position: ``(3,)`` centre of the sphere at ``+position``.
      radius: sphere radius.
    """

    excess_mass: float
    position: tuple[float, float, float]
    radius: float


@dataclasses.dataclass(frozen=True)
class RigidBody:
    """A box with coloured faces and a point-symmetric mass distribution.

    Attributes:
      shape: ``"cube"``, ``"prism"`` or ``"box"`` (the custom preset's); a label, the
        geometry is ``half_extents``.
      half_extents: ``(a, b, c)`` half side lengths along body x, y, z.
      matrix_mass: mass of the uniform box material.
      inclusions: dense sphere pairs; empty for a uniform body.
    """

    shape: str
    half_extents: tuple[float, float, float]
    matrix_mass: float
    inclusions: tuple[InclusionPair, ...] = ()

    @property
    def circumradius(self) -> float:
        """Radius of the sphere through the box's corners."""
        return math.sqrt(sum(h * h for h in self.half_extents))

    @property
    def total_mass(self) -> float:
        """Matrix mass plus both spheres of every inclusion pair."""
        return self.matrix_mass + 2 * sum(pair.excess_mass for pair in self.inclusions)


def inertia_from_mass_distribution(body: RigidBody) -> np.ndarray:
    """Inertia tensor ``J`` about the centre, in body axes, from the formula above.

    Args:
      body: the body.

    Returns:
      ``(3, 3)`` float64 inertia tensor.
    """
    a2, b2, c2 = (h * h for h in body.half_extents)
    inertia = body.matrix_mass / 3.0 * np.diag([b2 + c2, a2 + c2, a2 + b2])
    for pair in body.inclusions:
        p = np.asarray(pair.position, dtype=np.float64)
        # Parallel-axis term of one point mass, plus the sphere's own 2/5 m r^2, twice.
        point = np.dot(p, p) * np.eye(3) - np.outer(p, p)
        inertia = inertia + 2 * pair.excess_mass * (point + 0.4 * pair.radius**2 * np.eye(3))
    return inertia


def uniform_box_with_inertia(shape: str, inverse_inertia: np.ndarray) -> RigidBody:
    """The uniform box whose inertia tensor is exactly ``inv(inverse_inertia)``.

    Args:
      shape: label, ``"cube"`` or ``"prism"``.
      inverse_inertia: ``(3, 3)`` diagonal target ``J^-1``.

    Returns:
      A uniform `RigidBody` with mass ``2 tr(J)`` and circumradius ``sqrt(3)/2``.

    Raises:
      ValueError: the target is not diagonal or no box has it.
    """
    inverse_inertia = np.asarray(inverse_inertia, dtype=np.float64)
    if np.any(inverse_inertia != np.diag(np.diag(inverse_inertia))):
        raise ValueError(
            f"a uniform box has a diagonal inertia in its edge axes, got J^-1 = {inverse_inertia.tolist()}"
        )
    moments = 1.0 / np.diag(inverse_inertia)
    mass = 2.0 * float(np.sum(moments))
    squares = 1.5 / mass * (np.sum(moments) - 2.0 * moments)
    if np.any(squares <= 0):
        raise ValueError(f"no box has principal moments {moments.tolist()} (triangle inequality)")
    half_extents = tuple(float(h) for h in np.sqrt(squares))
    return RigidBody(shape=shape, half_extents=half_extents, matrix_mass=mass)


def scaled_to_trace(body: RigidBody, target_trace: float) -> RigidBody:
    """The same body with every mass scaled so that ``tr J == target_trace``.

    The non-uniform bodies are scaled to their uniform twin's trace so that, at the same
    ``|Pi0|``, they spin about as fast and their frames change as much per step.

    Args:
      body: the body to rescale.
      target_trace: desired trace of its inertia tensor.

    Returns:
      The rescaled `RigidBody`.
    """
    scale = target_trace / float(np.trace(inertia_from_mass_distribution(body)))
    inclusions = tuple(dataclasses.replace(pair, excess_mass=pair.excess_mass * scale) for pair in body.inclusions)
    return dataclasses.replace(body, matrix_mass=body.matrix_mass * scale, inclusions=inclusions)


def _format(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def _face_pyramid_vertices(half_extents: tuple[float, float, float], normal: tuple[int, int, int]) -> str:
    # The pyramid with the face as its base and the centre as its apex. The six of them
    # tile the box exactly: only the bases are ever visible, with no seams or z-fighting
    # at the edges, which thin face slabs would have.
    axis = int(np.flatnonzero(normal)[0])
    others = [i for i in range(3) if i != axis]
    vertices = []
    for first in (-1.0, 1.0):
        for second in (-1.0, 1.0):
            vertex = [0.0, 0.0, 0.0]
            vertex[axis] = normal[axis] * half_extents[axis]
            vertex[others[0]] = first * half_extents[others[0]]
            vertex[others[1]] = second * half_extents[others[1]]
            vertices.extend(vertex)
    return _format(vertices + [0.0, 0.0, 0.0])


def camera_distance(body: RigidBody) -> float:
    """Distance from the camera to the body's centre so every orientation fits the frame.

    Args:
      body: the body; its circumscribed sphere must fit the view cone.

    Returns:
      The camera's distance along world +z.
    """
    return _FRAME_MARGIN * body.circumradius / math.sin(math.radians(CAMERA_FOVY_DEGREES / 2))


def scene_xml(
    body: RigidBody,
    *,
    image_size: int = 28,
    timestep: float = 1e-3,
    inertia: np.ndarray | None = None,
) -> str:
    """MJCF of the body on a free joint, a fixed camera, a light and a black background.

    Physics: zero gravity, RK4. Without ``inertia`` MuJoCo computes the body's inertia
    from its geoms (the matrix box and the inclusion spheres, both in the invisible
    geom group 3; the coloured face pyramids are massless), which is the cross-check of
    `inertia_from_mass_distribution`. With ``inertia``, an explicit ``<inertial>`` sets
    it instead and MuJoCo's compiler validates it (it refuses non-physical tensors).

    Args:
      body: the body to place at the origin.
      image_size: the offscreen framebuffer must be at least this large.
      timestep: physics timestep.
      inertia: optional ``(3, 3)`` inertia tensor overriding the geoms' one.

    Returns:
      The MJCF document as a string.
    """
    distance = camera_distance(body)
    assets = [
        f'<material name="face{face}" rgba="{_format(rgb)} 1" specular="0" shininess="0" reflectance="0"/>'
        for face, rgb in FACE_COLOURS.items()
    ]
    assets += [
        f'<mesh name="face{face}" vertex="{_face_pyramid_vertices(body.half_extents, normal)}"/>'
        for face, normal in FACE_NORMALS.items()
    ]
    face_geoms = [
        f'<geom name="face{face}" type="mesh" mesh="face{face}" mass="0" material="face{face}"/>'
        for face in FACE_NORMALS
    ]
    inertial = ""
    if inertia is not None:
        j = np.asarray(inertia, dtype=np.float64)
        full = _format([j[0, 0], j[1, 1], j[2, 2], j[0, 1], j[0, 2], j[1, 2]])
        inertial = f'<inertial pos="0 0 0" mass="{body.total_mass!r}" fullinertia="{full}"/>'
    mass_geoms = [
        f'<geom name="matrix" type="box" size="{_format(body.half_extents)}" mass="{body.matrix_mass!r}" group="3"/>'
    ]
    for index, pair in enumerate(body.inclusions):
        for sign, label in ((1.0, "plus"), (-1.0, "minus")):
            position = _format(sign * np.asarray(pair.position))
            mass_geoms.append(
                f'<geom name="inclusion{index}_{label}" type="sphere" size="{pair.radius!r}" pos="{position}" '
                f'mass="{pair.excess_mass!r}" group="3"/>'
            )
    if inertia is not None:
        mass_geoms = []  # the explicit <inertial> carries the mass
    body_geoms = "\n      ".join(mass_geoms + face_geoms)
    framebuffer = max(64, image_size)
    return f"""<mujoco model="{body.shape}">
  <compiler angle="radian" inertiafromgeom="auto"/>
  <option gravity="0 0 0" integrator="RK4" timestep="{timestep!r}">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="{framebuffer}" offheight="{framebuffer}"/>
    <quality offsamples="4" shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0 0 0" specular="0 0 0"/>
  </visual>
  <asset>
    {chr(10).join(assets)}
  </asset>
  <worldbody>
    <light name="key" directional="true" pos="0 0 {distance!r}" dir="0 0 -1"
           diffuse="0.65 0.65 0.65" specular="0 0 0" castshadow="false"/>
    <camera name="camera" pos="0 0 {distance!r}" xyaxes="1 0 0 0 1 0" fovy="{CAMERA_FOVY_DEGREES!r}"/>
    <body name="body">
      <freejoint name="free"/>
      {inertial}
      {body_geoms}
    </body>
  </worldbody>
</mujoco>
"""


@dataclasses.dataclass(frozen=True)
class Preset:
    """A dataset's body and the inverse inertia its simulators use.

    Attributes:
      name: preset name, as in ``datagen/configs``.
      body: what is rendered; for ``inertia_source == "mass distribution"`` also what
        MuJoCo simulates (it computes the inertia from the body's geoms).
      inverse_inertia: ``(3, 3)`` body-frame ``J^-1`` given to the simulators.
      inertia_source: ``"mass distribution"`` or ``"paper appendix"`` (a tensor given
        directly, which no mass distribution need have).
      description: one line for humans and metadata.
    """

    name: str
    body: RigidBody
    inverse_inertia: np.ndarray
    inertia_source: str
    description: str

    @property
    def inertia(self) -> np.ndarray:
        """``J = inv(J^-1)``, symmetrised."""
        inertia = np.linalg.inv(self.inverse_inertia)
        return 0.5 * (inertia + inertia.T)


UNIFORM_CUBE_INVERSE_INERTIA = 3.0 * np.eye(3)
UNIFORM_PRISM_INVERSE_INERTIA = np.diag([2.4, 0.71, 0.6])
# The paper's appendix, verbatim. The cube's is indefinite and the prism's inverse breaks
# the triangle inequality (BUILD_NOTES.md, "The paper's errata"): no physical body has either.
PAPER_NU_CUBE_INVERSE_INERTIA = np.array(
    [
        [4.52677669, -2.61906366, -0.43651061],
        [-2.61906366, 1.34388683, -0.77601886],
        [-0.43651061, -0.77601886, -0.12933648],
    ]
)
PAPER_NU_PRISM_INVERSE_INERTIA = np.array(
    [
        [2.36999579, 0.12136536, 0.39443742],
        [0.12136536, 0.67762326, 0.2022756],
        [0.39443742, 0.2022756, 0.6573957],
    ]
)


def _non_uniform(uniform: RigidBody, inclusions: tuple[InclusionPair, ...], inclusion_scale: float) -> RigidBody:
    # Inclusion masses are given per unit matrix mass, then the whole body is scaled to
    # the uniform twin's trace.
    scaled = tuple(dataclasses.replace(p, excess_mass=p.excess_mass * inclusion_scale) for p in inclusions)
    body = dataclasses.replace(uniform, inclusions=scaled)
    return scaled_to_trace(body, float(np.trace(inertia_from_mass_distribution(uniform))))


def _build_presets() -> dict[str, Preset]:
    cube = uniform_box_with_inertia("cube", UNIFORM_CUBE_INVERSE_INERTIA)
    prism = uniform_box_with_inertia("prism", UNIFORM_PRISM_INVERSE_INERTIA)
    nu_cube = _non_uniform(
        cube,
        (InclusionPair(0.5, (0.30, 0.25, 0.10), 0.08), InclusionPair(0.25, (-0.15, 0.30, -0.30), 0.08)),
        inclusion_scale=cube.matrix_mass,
    )
    nu_prism = _non_uniform(
        prism,
        (InclusionPair(0.5, (0.40, 0.30, -0.12), 0.05), InclusionPair(0.5, (0.20, -0.30, 0.12), 0.05)),
        inclusion_scale=prism.matrix_mass,
    )

    def from_mass(name: str, body: RigidBody, description: str) -> Preset:
        inverse = np.linalg.inv(inertia_from_mass_distribution(body))
        return Preset(name, body, 0.5 * (inverse + inverse.T), "mass distribution", description)

    presets = [
        Preset("uniform_cube", cube, UNIFORM_CUBE_INVERSE_INERTIA, "mass distribution", "uniform cube, J^-1 = 3 I"),
        Preset(
            "uniform_prism",
            prism,
            UNIFORM_PRISM_INVERSE_INERTIA,
            "mass distribution",
            "uniform prism sized so that J^-1 = diag(2.4, 0.71, 0.6)",
        ),
        from_mass("nu_cube", nu_cube, "cube with two point-symmetric pairs of dense inclusions"),
        from_mass("nu_prism", nu_prism, "prism with two point-symmetric pairs of dense inclusions"),
        Preset(
            "paper_nu_cube",
            cube,
            PAPER_NU_CUBE_INVERSE_INERTIA,
            "paper appendix",
            "the paper's non-uniform cube J^-1, verbatim: indefinite, not a physical body",
        ),
        Preset(
            "paper_nu_prism",
            prism,
            PAPER_NU_PRISM_INVERSE_INERTIA,
            "paper appendix",
            "the paper's non-uniform prism J^-1, verbatim: breaks the triangle inequality",
        ),
    ]
    return {preset.name: preset for preset in presets}


PRESETS: dict[str, Preset] = _build_presets()


def get_preset(name: str) -> Preset:
    """The preset called ``name``.

    Args:
      name: one of `PRESETS`.

    Returns:
      The `Preset`.

    Raises:
      ValueError: unknown name; the message lists the known ones.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}")
    return PRESETS[name]
