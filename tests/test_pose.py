import numpy as np
import pytest

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.core.rotation import euler_to_rotvec, rotvec_to_euler


def test_euler_round_trip():
    for yaw, pitch, roll in [(0, 0, 0), (30, -15, 10), (-25, 12, -8)]:
        got = rotvec_to_euler(euler_to_rotvec(yaw, pitch, roll))
        np.testing.assert_allclose(got, (yaw, pitch, roll), atol=1e-9)


def test_vector_round_trip_and_projection():
    pose = WeakPerspectivePose.from_euler(1.8, 20, -5, 3, tx=300, ty=200, depth_offset=1000)
    again = WeakPerspectivePose.from_vector(pose.full_vector)
    np.testing.assert_allclose(again.full_vector, pose.full_vector)
    assert pose.vector.shape == (6,) and pose.full_vector.shape == (7,)
    v = np.random.default_rng(0).normal(size=(10, 3)) * 50
    cam = pose.to_camera(v, pixels_per_mm=1.8)
    # The camera point seen through the orthographic camera is the weak-perspective projection.
    np.testing.assert_allclose(cam[:, :2] * 1.8, pose.project(v), atol=1e-9)
    # Same scale as the camera: the posed shape is rigid (distances preserved).
    d0 = np.linalg.norm(v[0] - v[1])
    assert abs(np.linalg.norm(cam[0] - cam[1]) - d0) < 1e-9


def test_identity_rotation_is_frontal():
    pose = WeakPerspectivePose.from_euler(2.0, 0, 0, 0)
    np.testing.assert_allclose(pose.rotation, np.eye(3), atol=1e-12)


def test_bad_pose_values():
    with pytest.raises(ValueError, match="pose vector: expected 6 or 7 values, got 5"):
        WeakPerspectivePose.from_vector(np.zeros(5))
    with pytest.raises(ValueError, match="positive px/mm"):
        WeakPerspectivePose.from_euler(0.0, 0, 0, 0)
    with pytest.raises(ValueError, match="non-finite"):
        WeakPerspectivePose(np.nan)


def test_similarity_recovers_a_known_similarity_and_matches_the_closed_form():
    from scipy.spatial.transform import Rotation

    from d3dmm.core.similarity import similarity

    rng = np.random.default_rng(7)
    source = rng.normal(size=(30, 3)) * [40, 50, 20]
    rotation = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    target = 1.7 * source @ rotation.T + [5.0, -3.0, 900.0]
    s, r, t = similarity(source, target)
    assert s == pytest.approx(1.7) and np.allclose(r, rotation) and np.allclose(t, [5.0, -3.0, 900.0])
    # Noisy and weighted: the same as Umeyama's SVD closed form.
    noisy = target + rng.normal(size=target.shape)
    w = rng.uniform(0.5, 2.0, len(source))
    s, r, t = similarity(source, noisy, w)
    wn = w / w.sum()
    ms, mt = wn @ source, wn @ noisy
    u, d, vt = np.linalg.svd(((noisy - mt) * wn[:, None]).T @ (source - ms))
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r_ref = u @ sign @ vt
    s_ref = np.trace(np.diag(d) @ sign) / (wn @ np.sum((source - ms) ** 2, axis=1))
    assert np.allclose(r, r_ref, atol=1e-10) and s == pytest.approx(s_ref, rel=1e-10)
    np.testing.assert_allclose(t, mt - s_ref * r_ref @ ms, atol=1e-8)
    # A mirrored target still gets a proper rotation.
    _, r, _ = similarity(source, source * [-1, 1, 1], allow_scale=False)
    assert np.linalg.det(r) == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"similarity: expected two \(m, 3\) point sets"):
        similarity(source[:2], target[:2])
