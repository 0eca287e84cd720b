"""so3jax.inertia: the SPD parameterisation, its inverse, and physical validation."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation as ScipyRotation

from so3jax import inertia

# The paper's appendix tensors, given as J^-1 (BUILD_NOTES.md, "The paper's errata").
PAPER_NU_CUBE_INVERSE = np.array(
    [
        [4.52677669, -2.61906366, -0.43651061],
        [-2.61906366, 1.34388683, -0.77601886],
        [-0.43651061, -0.77601886, -0.12933648],
    ]
)
PAPER_NU_PRISM_INVERSE = np.array(
    [[2.36999579, 0.12136536, 0.39443742], [0.12136536, 0.67762326, 0.2022756], [0.39443742, 0.2022756, 0.6573957]]
)

params_strategy = arrays(np.float64, 6, elements=st.floats(-4.0, 4.0))


def point_mass_inertia(masses: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """J = sum m (|r|^2 I - r r^T), independently of the code under test."""
    return sum(m * (np.dot(r, r) * np.eye(3) - np.outer(r, r)) for m, r in zip(masses, positions, strict=True))


@given(params_strategy)
def test_spd_from_params_is_symmetric_positive_definite_and_invertible(params):
    with jax.enable_x64(True):
        matrix = np.asarray(inertia.spd_from_params(jnp.asarray(params)))
        np.testing.assert_array_equal(matrix, matrix.T)
        assert np.linalg.eigvalsh(matrix)[0] > 0
        np.testing.assert_allclose(
            inertia.params_from_spd(jnp.asarray(matrix)), params, atol=1e-7 * max(1.0, np.abs(params).max() ** 2)
        )


@given(arrays(np.float64, (5, 3), elements=st.floats(-1.0, 1.0)), arrays(np.float64, 5, elements=st.floats(0.1, 3.0)))
def test_params_from_spd_inverts_on_physical_tensors(positions, masses):
    matrix = point_mass_inertia(masses, positions) + 1e-2 * np.eye(3)
    with jax.enable_x64(True):
        recovered = inertia.spd_from_params(inertia.params_from_spd(jnp.asarray(matrix)))
    np.testing.assert_allclose(recovered, matrix, rtol=1e-10, atol=1e-12)


def test_spd_from_params_gradient_matches_finite_differences(x64):
    check_grads(inertia.spd_from_params, (jnp.array([0.3, -1.2, 2.0, 0.5, -0.7, 0.1]),), order=2, modes=("fwd", "rev"))


def test_spd_from_params_batches_and_jits():
    params = jnp.asarray(np.random.default_rng(0).normal(size=(7, 6)), jnp.float32)
    batched = jax.jit(jax.vmap(inertia.spd_from_params))(params)
    np.testing.assert_allclose(batched[3], inertia.spd_from_params(params[3]), rtol=1e-6)
    assert batched.shape == (7, 3, 3)


@given(arrays(np.float64, (6, 3), elements=st.floats(-1.0, 1.0)), arrays(np.float64, 6, elements=st.floats(0.1, 3.0)))
def test_every_point_mass_body_passes_validation(positions, masses):
    # A real body always satisfies the triangle inequality: validation must never warn.
    matrix = point_mass_inertia(masses, positions)
    if np.linalg.eigvalsh(matrix)[0] <= 1e-6 * np.abs(matrix).max():
        return  # collinear masses: a degenerate (rod) body, not positive definite
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        moments = inertia.validate_inertia(matrix)
    np.testing.assert_allclose(moments, np.linalg.eigvalsh(matrix), rtol=1e-9)


def test_validate_refuses_paper_non_uniform_cube():
    with pytest.raises(ValueError, match="paper_nu_cube.*not positive definite"):
        inertia.validate_inverse_inertia(PAPER_NU_CUBE_INVERSE, name="paper_nu_cube")
    eigenvalues = np.linalg.eigvalsh(PAPER_NU_CUBE_INVERSE)
    np.testing.assert_allclose(eigenvalues, [-1.02, 0.76, 6.0], atol=0.02)  # as BUILD_NOTES.md says


def test_validate_flags_paper_non_uniform_prism():
    with pytest.warns(inertia.NonPhysicalInertiaWarning, match="triangle inequality"):
        moments = inertia.validate_inverse_inertia(PAPER_NU_PRISM_INVERSE, name="paper_nu_prism")
    np.testing.assert_allclose(moments, [0.405, 1.260, 2.273], atol=2e-3)
    with pytest.raises(ValueError, match="triangle inequality"):
        inertia.validate_inverse_inertia(PAPER_NU_PRISM_INVERSE, strict=True)


@pytest.mark.parametrize("inverse", [3.0 * np.eye(3), np.diag([2.4, 0.71, 0.6])])
def test_validate_accepts_paper_uniform_tensors_silently(inverse):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        moments = inertia.validate_inverse_inertia(inverse, strict=True)
    np.testing.assert_allclose(moments, np.sort(1.0 / np.diag(inverse)))


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.eye(2), "3x3"),
        (np.array([[1.0, 0.1, 0], [0, 1, 0], [0, 0, 1]]), "not symmetric"),
        (np.diag([1.0, np.nan, 1.0]), "non-finite"),
        (np.diag([1.0, 1.0, 0.0]), "not positive definite"),
        (np.diag([1.0, 1.0, 3.0]), "triangle inequality"),
    ],
)
def test_validate_names_the_field_and_the_problem(matrix, message):
    with pytest.raises(ValueError, match=f"config.inertia.*{message}"):
        inertia.validate_inertia(matrix, name="config.inertia", strict=True)


def test_normalised_principal_moments_are_scale_and_frame_free():
    matrix = np.array([[2.0, 0.3, -0.1], [0.3, 1.1, 0.2], [-0.1, 0.2, 0.7]])
    rotation = ScipyRotation.random(random_state=1).as_matrix()
    expected = np.linalg.eigvalsh(matrix) / np.trace(matrix)
    for transformed in [matrix, 17.0 * matrix, rotation @ matrix @ rotation.T]:
        np.testing.assert_allclose(
            inertia.normalised_principal_moments(jnp.asarray(transformed, jnp.float32)), expected, rtol=1e-5
        )
