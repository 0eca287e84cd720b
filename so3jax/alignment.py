"""Reading a learned latent frame and inertia against the truth (host-side numpy).

From images alone the latent rotations are defined up to two constant rotations: the
encoder may learn ``R_enc_t = C R_t B^T`` with a world-side ``C`` (a fixed change of
camera frame) and a body-side ``B`` (a fixed change of body frame). The body-frame
angular velocity then transforms as ``Omega_enc = B Omega`` and the inertia as
``J_enc = s B J B^T`` for any positive scale ``s`` (Euler's equation does not fix it,
BUILD_NOTES.md, "The paper's errata"). So a learned ``J`` is compared with the truth by
scale- and frame-free quantities, the sorted eigenvalues over their sum, and its
principal axes only after ``B`` is estimated by `align_latent_frame`.
"""

from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation as ScipyRotation


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation ``R`` maximising ``trace(R^T M)`` (the polar factor, det forced to +1)."""
    u, _, vt = np.linalg.svd(matrix)
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    return u @ fix @ vt


def orthogonal_procrustes(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rotation ``R`` minimising ``sum_i |R source_i - target_i|^2`` (Kabsch).

    Args:
      source: ``(n, 3)`` vectors.
      target: ``(n, 3)`` vectors.

    Returns:
      ``(3, 3)`` proper rotation.
    """
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"source and target must both be (n, 3), got {source.shape} and {target.shape}")
    return nearest_rotation(target.T @ source)


def body_increments(rotations: np.ndarray, span: int = 1) -> np.ndarray:
    """``log(R_t^T R_{t+span})`` of ``(N, T, 3, 3)`` rotations: ``(N, T-span, 3)`` body-frame rotation vectors."""
    relative = np.swapaxes(rotations[:, :-span], -1, -2) @ rotations[:, span:]
    return ScipyRotation.from_matrix(relative.reshape(-1, 3, 3)).as_rotvec().reshape(*relative.shape[:2], 3)


class FrameAlignment(NamedTuple):
    """``R_enc ~= world R_true body^T`` and how well it holds.

    Attributes:
      world: ``(3, 3)`` the constant ``C``.
      body: ``(3, 3)`` the constant ``B``; a body-frame vector ``x`` of the true body
        frame is ``B x`` in the latent body frame.
      residual_rad: mean angle between ``C R_true B^T`` and ``R_enc``.
      angles_rad: ``(N, T)`` that angle for every frame.
    """

    world: np.ndarray
    body: np.ndarray
    residual_rad: float
    angles_rad: np.ndarray | None = None


def angles_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The geodesic angle (rad) of ``a^T b`` for rotations ``(..., 3, 3)`` (scipy's magnitude)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    relative = np.swapaxes(a, -1, -2) @ b
    return ScipyRotation.from_matrix(relative.reshape(-1, 3, 3)).magnitude().reshape(relative.shape[:-2])


def align_latent_frame(encoded: np.ndarray, true: np.ndarray, *, iterations: int = 50) -> FrameAlignment:
    """Two-sided orthogonal Procrustes between encoded and true rotations.

    Minimises ``sum_{k,t} |C R_true B^T - R_enc|_F^2`` over rotations ``C`` and ``B``:
    ``B`` starts from the Kabsch fit of the body-frame increments (``log(R_t^T R_{t+1})``
    transforms by ``B`` alone), then ``C`` and ``B`` are alternately solved in closed
    form, each step lowering the cost.

    Args:
      encoded: ``(N, T, 3, 3)`` encoded rotations (T >= 2).
      true: ``(N, T, 3, 3)`` ground-truth rotations of the same frames.
      iterations: alternating steps.

    Returns:
      The `FrameAlignment`.
    """
    encoded, true = np.asarray(encoded, np.float64), np.asarray(true, np.float64)
    if encoded.shape != true.shape or encoded.shape[-2:] != (3, 3) or encoded.ndim != 4 or encoded.shape[1] < 2:
        raise ValueError(f"encoded and true must both be (N, T>=2, 3, 3), got {encoded.shape} and {true.shape}")
    flat_encoded, flat_true = encoded.reshape(-1, 3, 3), true.reshape(-1, 3, 3)
    body = orthogonal_procrustes(body_increments(true).reshape(-1, 3), body_increments(encoded).reshape(-1, 3))
    for _ in range(iterations):
        world = nearest_rotation(np.einsum("nij,jk,nlk->il", flat_encoded, body, flat_true))
        body = nearest_rotation(np.einsum("nji,jk,nkl->il", flat_true, world.T, flat_encoded).T)
    world = nearest_rotation(np.einsum("nij,jk,nlk->il", flat_encoded, body, flat_true))
    residual = angles_between(world @ flat_true @ body.T, flat_encoded)
    return FrameAlignment(
        world=world, body=body, residual_rad=float(np.mean(residual)), angles_rad=residual.reshape(encoded.shape[:2])
    )


def normalised_moments(inertia_tensor: np.ndarray) -> np.ndarray:
    """Sorted eigenvalues of a symmetric ``J`` over their sum: free of scale and frame."""
    eigenvalues = np.linalg.eigvalsh(np.asarray(inertia_tensor, np.float64))
    return eigenvalues / eigenvalues.sum()


def compare_inertia(learned: np.ndarray, true: np.ndarray, body: np.ndarray | None = None) -> dict:
    """A learned ``J`` against the true one, through identifiable quantities only.

    Args:
      learned: ``(3, 3)`` learned ``J`` (latent body frame, any scale).
      true: ``(3, 3)`` true ``J`` (true body frame).
      body: the `FrameAlignment.body` rotation, or None to skip the axes.

    Returns:
      ``learned_normalised_moments``, ``true_normalised_moments``, their
      ``relative_error`` per moment and its ``max_relative_error``; with ``body`` also
      ``axis_angles_deg``, the angle between each learned principal axis (moved into the
      true body frame, ``B^T``) and the true axis of the same rank, sign-free, in [0, 90].
    """
    learned_moments, true_moments = normalised_moments(learned), normalised_moments(true)
    relative = np.abs(learned_moments - true_moments) / true_moments
    report = {
        "learned_normalised_moments": learned_moments.tolist(),
        "true_normalised_moments": true_moments.tolist(),
        "relative_error": relative.tolist(),
        "max_relative_error": float(relative.max()),
    }
    if body is not None:
        _, learned_axes = np.linalg.eigh(body.T @ np.asarray(learned, np.float64) @ body)
        _, true_axes = np.linalg.eigh(np.asarray(true, np.float64))
        cosines = np.clip(np.abs(np.sum(learned_axes * true_axes, axis=0)), 0.0, 1.0)
        report["axis_angles_deg"] = np.degrees(np.arccos(cosines)).tolist()
    return report


# Bins of a frame's angle from the nearest face-on view, degrees (a box's widest view, along a
# body diagonal, is arctan(sqrt(2)) = 54.7 degrees from every face normal).
FACE_ON_BINS_DEG = (0.0, 10.0, 20.0, 30.0, 55.0)


def view_axis(metadata) -> np.ndarray | None:
    """The camera's viewing axis in the world frame, from a dataset's ``metadata.json``.

    Args:
      metadata: the dataset's metadata (its ``camera.position`` and ``camera.looks_at``).

    Returns:
      ``(3,)`` the unit vector from ``looks_at`` to ``position``, or None for a dataset
      whose metadata records no camera.
    """
    camera = metadata.get("camera") or {}
    if "position" not in camera or "looks_at" not in camera:
        return None
    axis = np.subtract(camera["position"], camera["looks_at"]).astype(np.float64)
    return axis / np.linalg.norm(axis)


def face_on_angles_deg(true_rotations: np.ndarray, view_axis: np.ndarray) -> np.ndarray:
    """Each frame's angle between the viewing axis and the body's nearest face normal, degrees.

    The viewing axis in the body frame is ``R^T v``; its largest absolute component is the
    cosine to the nearest of the six face normals ``+-e_i``. At 0 degrees the camera sees
    one face alone, which a box's symmetries about the viewing axis leave unchanged (a
    half turn for a rectangle, a quarter turn for a square face): the frame's pose is then
    not a function of its image.

    Args:
      true_rotations: ``(..., 3, 3)`` body-to-world rotations.
      view_axis: ``(3,)`` the viewing axis in the world frame (either sign).

    Returns:
      ``(...)`` angles in [0, 54.74] degrees.
    """
    view = np.asarray(view_axis, np.float64)
    view = view / np.linalg.norm(view)
    body_view = np.einsum("...ji,j->...i", np.asarray(true_rotations, np.float64), view)
    return np.degrees(np.arccos(np.clip(np.max(np.abs(body_view), axis=-1), 0.0, 1.0)))


def residual_by_view(
    angles_rad: np.ndarray, true_rotations: np.ndarray, view_axis: np.ndarray, *, bins_deg=FACE_ON_BINS_DEG
) -> list[dict]:
    """The alignment residual of frames grouped by how face-on the camera sees the body.

    Args:
      angles_rad: ``(N, T)`` `FrameAlignment.angles_rad`.
      true_rotations: ``(N, T, 3, 3)`` the frames' true rotations.
      view_axis: ``(3,)`` the camera's viewing axis in the world frame.
      bins_deg: increasing bin edges of `face_on_angles_deg`.

    Returns:
      One dict a bin: ``face_on_deg`` (its edges), ``fraction_of_frames``, and over its
      frames ``mean_rad``, ``median_rad``, ``fraction_within_0.2_rad`` and
      ``share_of_misses`` (its part of all frames beyond 0.2 rad); the statistics are
      None for an empty bin.
    """
    angles = np.asarray(angles_rad, np.float64).reshape(-1)
    face_on = face_on_angles_deg(true_rotations, view_axis).reshape(-1)
    if angles.shape != face_on.shape:
        raise ValueError(f"angles_rad has {angles.size} frames, true_rotations {face_on.size}")
    misses = max(int(np.sum(angles >= 0.2)), 1)
    rows = []
    for low, high in zip(bins_deg[:-1], bins_deg[1:], strict=True):
        inside = (face_on >= low) & (face_on < high)
        chosen = angles[inside]
        rows.append({
            "face_on_deg": [float(low), float(high)],
            "fraction_of_frames": float(np.mean(inside)),
            "mean_rad": float(np.mean(chosen)) if chosen.size else None,
            "median_rad": float(np.median(chosen)) if chosen.size else None,
            "fraction_within_0.2_rad": float(np.mean(chosen < 0.2)) if chosen.size else None,
            "share_of_misses": float(np.sum(chosen >= 0.2) / misses),
        })  # fmt: skip
    return rows


def speed_clear_of_face_on(
    encoded: np.ndarray, true_rotations: np.ndarray, view_axis: np.ndarray, *, clear_deg: float = 20.0
) -> dict:
    """The latent's speed against the truth on the frame pairs the camera sees clear of face-on.

    An encoder that cannot tell a face-on frame's pose (`face_on_angles_deg`) may jump by
    a symmetry of the face there, up to pi rad in one frame, which the mean speed of all
    pairs counts; the pairs whose two frames are both more than ``clear_deg`` from face-on
    measure the speed where the images do fix the pose.

    Args:
      encoded: ``(N, T, 3, 3)`` encoded rotations.
      true_rotations: ``(N, T, 3, 3)`` the frames' true rotations.
      view_axis: ``(3,)`` the camera's viewing axis in the world frame.
      clear_deg: the least angle from face-on of both frames of a kept pair.

    Returns:
      ``clear_deg``, ``fraction_of_pairs`` kept, ``speed_ratio`` (mean encoded over mean
      true angle a frame, on the kept pairs; None if none is kept) and
      ``median_speed_ratio`` (median over median, all pairs).
    """
    encoded_speed = np.linalg.norm(body_increments(np.asarray(encoded, np.float64)), axis=-1)
    true_speed = np.linalg.norm(body_increments(np.asarray(true_rotations, np.float64)), axis=-1)
    face_on = face_on_angles_deg(true_rotations, view_axis)
    clear = (face_on[:, :-1] > clear_deg) & (face_on[:, 1:] > clear_deg)
    return {
        "clear_deg": float(clear_deg),
        "fraction_of_pairs": float(np.mean(clear)),
        "speed_ratio": float(encoded_speed[clear].mean() / true_speed[clear].mean()) if clear.any() else None,
        "median_speed_ratio": float(np.median(encoded_speed) / np.median(true_speed)),
    }


def turn_rate(encoded: np.ndarray, true_rotations: np.ndarray, *, spans: tuple[int, ...] = (1, 5, 10)) -> dict:
    """The latent's rate of turning against the truth, with the encoder's jitter taken out.

    The angle of ``R_t^T R_{t+s}`` over a span of ``s`` frames is the body's turn in those
    frames, disturbed by the encoder's error at both ends. An unbiased error of a few
    hundredths of a radian a frame still lengthens every short turn (in 3D
    ``E|a + n| ~ |a| + sigma^2 / |a|`` for a turn ``a`` and an error ``n`` of variance
    ``sigma^2`` an axis), so the mean speed over one frame counts the jitter as speed. The
    jitter's part of the mean angle falls with the span, the rate's grows: the slope of the
    mean angle between the two longest spans ``s1 < s2`` is the rate, short by about
    ``sigma^2 / (|a_1| |a_2|)`` (1 % at 0.05 rad an axis over turns of 0.5 and 1 rad).

    Args:
      encoded: ``(N, T, 3, 3)`` encoded rotations.
      true_rotations: ``(N, T, 3, 3)`` the frames' true rotations.
      spans: frame spans, increasing; those of ``T`` frames or more are left out.

    Returns:
      ``spans`` kept, ``encoded_rad`` and ``true_rad`` (mean angle over each span),
      ``ratio`` (their ratio a span), ``rate_ratio`` (encoded over true slope of the mean
      angle between the two longest spans; None with fewer than two) and ``true_max_rad``
      (the largest true turn over the longest span: the angles fold above pi, so the
      figures hold while it stays clear of pi).
    """
    encoded, true_rotations = np.asarray(encoded, np.float64), np.asarray(true_rotations, np.float64)
    if encoded.shape != true_rotations.shape or encoded.ndim != 4 or encoded.shape[-2:] != (3, 3):
        raise ValueError(
            f"encoded and true_rotations must both be (N, T, 3, 3), got {encoded.shape} and {true_rotations.shape}"
        )
    if list(spans) != sorted(set(spans)) or spans[0] < 1:
        raise ValueError(f"spans must be increasing positive frame counts, got {spans}")
    kept = [int(span) for span in spans if span < encoded.shape[1]]

    def angles(rotations, span):
        return np.linalg.norm(body_increments(rotations, span), axis=-1)

    encoded_rad = [float(angles(encoded, span).mean()) for span in kept]
    true_rad = [float(angles(true_rotations, span).mean()) for span in kept]
    rate_ratio = None
    if len(kept) >= 2 and true_rad[-1] > true_rad[-2]:
        rate_ratio = (encoded_rad[-1] - encoded_rad[-2]) / (true_rad[-1] - true_rad[-2])
    return {
        "spans": kept,
        "encoded_rad": encoded_rad,
        "true_rad": true_rad,
        "ratio": [e / t if t > 0 else None for e, t in zip(encoded_rad, true_rad, strict=True)],
        "rate_ratio": rate_ratio,
        "true_max_rad": float(angles(true_rotations, kept[-1]).max()) if kept else None,
    }
