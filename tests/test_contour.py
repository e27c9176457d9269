"""Landmarks as people annotate them: the jaw on the face's visible outline, the brows on the
eyebrow's upper edge, the nose bridge on the ridge as seen, and the annotator's error."""

import numpy as np
import pytest

from d3dmm.training.config import Config
from d3dmm.core.contour import CONTOUR, contour_candidates, outline_vertices
from d3dmm.fit.landmark_fit import landmark_linear_fit
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.io.sample import load_sample
from d3dmm.training.annotation import annotator_offsets
from d3dmm.training.synth import synthesize


def test_the_outline_vertex_is_the_farthest_out_of_its_strip(small_model):
    candidates = contour_candidates(small_model)
    assert sorted(candidates) == list(CONTOUR)
    for yaw in (-30.0, 0.0, 25.0):
        rot = WeakPerspectivePose.from_euler(1.0, yaw=yaw, pitch=5.0, roll=8.0, tx=0, ty=0).rotation
        axis = rot[:2, 0] / np.linalg.norm(rot[:2, 0])
        chosen = outline_vertices(candidates, small_model.mean, rot)
        for i, v in chosen.items():
            side = np.sign(small_model.mean[small_model.landmark_ids[i], 0])
            out = side * ((small_model.mean[candidates[i]] @ rot.T)[:, :2] @ axis)
            assert v in candidates[i] and side * ((small_model.mean[v] @ rot.T)[:2] @ axis) == pytest.approx(out.max())


@pytest.fixture(scope="module")
def conventions(small_model, tmp_path_factory):
    root = tmp_path_factory.mktemp("conventions")
    out = {}
    for convention, jitter, bias in (("vertices", 0.015, 0.02), ("annotated", 0.015, 0.0), ("annotated", 0.0, 0.0),
                                     ("annotated", 0.0, 0.02)):
        c = Config()
        c.data.identities, c.data.samples_per_identity, c.data.seed = 4, 2, 3
        c.data.height, c.data.width, c.data.pixels_per_mm = 240, 320, 0.9
        c.data.landmarks, c.data.annotator_jitter, c.data.annotator_bias = convention, jitter, bias
        path = root / f"{convention}{jitter}{bias}"
        synthesize(c, path, model=small_model, progress=False)
        out[convention, jitter, bias] = [load_sample(p) for p in sorted((path / "samples").glob("*.npz"))]
    return out


def test_annotated_points_follow_the_convention_and_the_vertices_are_kept(conventions, small_model):
    vertices, jittered, exact, biased = (conventions[k] for k in (("vertices", 0.015, 0.02), ("annotated", 0.015, 0.0),
                                                                  ("annotated", 0.0, 0.0), ("annotated", 0.0, 0.02)))
    jaw = list(CONTOUR)
    fixed = [8] + list(range(31, 68))  # chin, nostrils, eyes, mouth: at their vertices
    inner = list(range(17, 68))
    offsets = annotator_offsets(3, 0.02)
    for v, a, e, b in zip(vertices, jittered, exact, biased):
        # The same faces: the vertex convention's landmarks are the annotated samples' vertices.
        np.testing.assert_array_equal(v.landmarks, v.landmarks_vertices)
        np.testing.assert_array_equal(a.landmarks_vertices, v.landmarks)
        np.testing.assert_array_equal(e.image, a.image)
        # Without the annotator's error the points with a vertex stay on it.
        np.testing.assert_allclose(e.landmarks[fixed], e.landmarks_vertices[fixed], atol=1e-4)
        pose = WeakPerspectivePose.from_vector(e.pose)
        axis = pose.rotation[:2, 0] / np.linalg.norm(pose.rotation[:2, 0])
        up = -np.array([-axis[1], axis[0]])  # the face's up in the image (its y points down the face)
        # The jaw lies outward, on the outline; the brows on their upper edge, above the vertex.
        side = np.sign(small_model.mean[small_model.landmark_ids[jaw], 0])
        outward = side * ((e.landmarks[jaw] - e.landmarks_vertices[jaw]) @ axis)
        assert outward.min() >= -1.0 and outward.mean() > 1.0
        brows = list(range(17, 27))
        assert ((e.landmarks[brows] - e.landmarks_vertices[brows]) @ up).mean() > 1.0
        # The nose bridge: evenly spaced from its top to the tip.
        gaps = np.linalg.norm(np.diff(e.landmarks[27:31], axis=0), axis=1)
        np.testing.assert_allclose(gaps, gaps.mean(), rtol=1e-4)
        iod = np.linalg.norm(e.landmarks[36] - e.landmarks[45])
        # The annotator's jitter: 0.015 outer-eye-corner distances per axis on every point.
        spread = np.std(a.landmarks[inner] - e.landmarks[inner]) / iod
        assert 0.008 < spread < 0.025
        # Their systematic offsets: the same on every image, in the face's frame.
        frame = np.array([[axis[0], -axis[1]], [axis[1], axis[0]]])
        np.testing.assert_allclose((b.landmarks - e.landmarks) @ frame / iod, offsets, atol=2e-4)


def test_the_contour_aware_fit_follows_the_outline(conventions, small_model):
    fixed, aware = [], []
    candidates = contour_candidates(small_model)
    for s in conventions["annotated", 0.0, 0.0]:
        truth = small_model.instance(s.alpha)
        landmarks = s.landmarks_vertices.copy()  # the jaw annotated, the rest at their vertices
        landmarks[list(CONTOUR)] = s.landmarks[list(CONTOUR)]
        for contour, errors in ((None, fixed), (candidates, aware)):
            alpha, _ = landmark_linear_fit(small_model, landmarks, lam=4.0, contour=contour)
            errors.append(np.sqrt(np.mean(np.sum((small_model.instance(alpha) - truth) ** 2, axis=1))))
    assert np.mean(aware) < 0.6 * np.mean(fixed)


def test_the_landmark_convention_is_checked():
    from d3dmm.training.config import DataConfig

    with pytest.raises(ValueError, match=r"\[data\] landmarks: expected one of vertices, annotated, got 'drawn'"):
        DataConfig(landmarks="drawn").validate("[data]")


def test_eos_edge_topology_matches_trimesh(small_model):
    import trimesh

    from d3dmm.training.eos_baseline import edge_topology

    faces, vertices = edge_topology(small_model.triangles)
    mesh = trimesh.Trimesh(small_model.mean, small_model.triangles, process=False)
    assert len(vertices) == len(mesh.edges_unique)
    border = [v for f, v in zip(faces, vertices) if f[1] == 0]
    groups = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    assert sorted(map(tuple, border)) == sorted(map(tuple, (mesh.edges_sorted[groups] + 1).tolist()))
    # Each interior edge's two faces hold both its vertices (1-based).
    for (f0, f1), (a, b) in list(zip(faces, vertices))[:500]:
        for f in (f0, f1):
            if f:
                assert {a - 1, b - 1} <= set(small_model.triangles[f - 1].tolist())


def test_eos_fits_with_its_contour_on_annotated_landmarks(conventions, small_model):
    pytest.importorskip("eos")
    from d3dmm.training.eos_baseline import EosFitter

    fitter = EosFitter(small_model, 10, contour=True)
    assert fitter.contour is not None
    s = conventions["annotated", 0.0, 0.0][0]
    alpha, pose = fitter.fit(s.landmarks, s.image.shape[:2])
    truth = small_model.instance(s.alpha)
    assert np.sqrt(np.mean(np.sum((small_model.instance(alpha) - truth) ** 2, axis=1))) < 15.0
    assert abs(pose.euler[0] - WeakPerspectivePose.from_vector(s.pose).euler[0]) < 15.0


def test_registration_holds_annotated_jaw_points_to_the_outline(default_model, tmp_path):
    small_model = default_model  # the built-in mesh reaches past the jaw, as the demo's
    from d3dmm.registration.config import RegistrationConfig
    from d3dmm.registration.register import register

    c = Config()
    c.data.identities, c.data.samples_per_identity, c.data.seed = 3, 1, 5  # the default image size
    # With the annotator's jitter, some outline points fall just inside the face and are lifted
    # to the depth at its edge.
    c.data.landmarks = "annotated"
    c.data.annotator_bias = 0.0  # the annotator's offsets bias every landmark; here only the sliding ones
    synthesize(c, tmp_path / "ds", model=small_model, progress=False)
    errors = {}
    for convention in ("vertices", "annotated"):  # the same annotated landmarks taken as vertices, and as they are
        for sample in sorted((tmp_path / "ds" / "samples").glob("*.npz")):
            s = load_sample(sample)
            assert s.landmark_convention == "annotated"
            r = register(small_model, s.points, s.landmarks, s.pixels_per_mm, RegistrationConfig(), convention=convention)
            truth = small_model.instance(s.alpha)
            fitted = small_model.instance(r.alpha)
            errors.setdefault(convention, []).append(np.sqrt(np.mean(np.sum((fitted - truth) ** 2, axis=1))))
    assert np.mean(errors["annotated"]) < 0.7 * np.mean(errors["vertices"])
