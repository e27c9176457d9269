import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.evaluation.protocol import SampleScorer, depth_error
from d3dmm.render.renderer import MeshRenderer
from d3dmm.evaluation.rigid import rigid_icp
from d3dmm.io.sample import Sample


def _sample(model, alpha, holes=True):
    ppm = 1.2
    pose = WeakPerspectivePose.from_euler(ppm, 15, -5, 3, tx=130, ty=140, depth_offset=900)
    verts = pose.to_camera(model.instance(alpha), ppm)
    r = MeshRenderer(verts, model.triangles).render(280, 260, ppm, shade=False)
    points = r.points.astype(np.float32)
    if holes:
        points[100:130, 80:200] = np.nan  # a missing band
    lm = np.full((68, 2), np.nan, np.float32)
    return Sample(image=np.zeros((280, 260), np.uint8), points=points, landmarks=lm,
                  landmarks_visible=np.zeros(68, bool), identity="x", pixels_per_mm=ppm,
                  depth_complete=r.depth.astype(np.float32), pose=pose.full_vector, alpha=alpha, vertices=verts), pose


def test_exact_fit_scores_zero(small_model):
    alpha = small_model.sample_alpha(np.random.default_rng(0))
    sample, _ = _sample(small_model, alpha)
    e = depth_error(small_model, sample.vertices, sample)
    assert e.face < 1e-3 and e.facial_component < 1e-3 and e.face_complete < 1e-3
    assert e.coverage > 0.999 and e.pixels > 5000


def test_depth_offset_is_removed(small_model):
    alpha = small_model.sample_alpha(np.random.default_rng(1))
    sample, _ = _sample(small_model, alpha)
    e = depth_error(small_model, sample.vertices + [0, 0, 25.0], sample)
    assert abs(e.offset_mm - 25.0) < 1e-3 and e.face < 1e-3


def test_mean_shape_scores_worse_than_truth_and_a_small_face_gains_nothing(small_model):
    alpha = small_model.sample_alpha(np.random.default_rng(2)) * 2
    sample, pose = _sample(small_model, alpha)
    mean = pose.to_camera(small_model.mean, sample.pixels_per_mm)
    e_mean = depth_error(small_model, mean, sample)
    assert e_mean.face > 0.5
    # Shrinking the fitted face about its centre leaves pixels uncovered; they take the
    # nearest fitted depth and still count.
    centre = sample.vertices.mean(axis=0)
    small = centre + 0.8 * (sample.vertices - centre)
    e_small = depth_error(small_model, small, sample)
    assert e_small.coverage < 0.9 and e_small.face > 1.0


def test_fill_limited_to_the_scored_pixels_is_the_same_there(small_model):
    from d3dmm.evaluation.metrics import fitted_depth

    alpha = small_model.sample_alpha(np.random.default_rng(2))
    sample, _ = _sample(small_model, alpha)
    centre = sample.vertices.mean(axis=0)
    small = centre + 0.7 * (sample.vertices - centre)  # leaves face pixels to fill
    scorer = SampleScorer(small_model, sample)
    shape = sample.points.shape[:2]
    full, covered = fitted_depth(small, small_model.triangles, shape, sample.pixels_per_mm)
    part, _ = fitted_depth(small, small_model.triangles, shape, sample.pixels_per_mm, needed=scorer.face)
    assert (scorer.face & ~covered).sum() > 500
    np.testing.assert_array_equal(part[scorer.face], full[scorer.face])
    assert np.isnan(part).any()  # outside the box round the face and the fit


def test_needs_true_regions(small_model):
    alpha = np.zeros(3)
    sample, _ = _sample(small_model, alpha)
    sample.vertices = None
    with pytest.raises(ValueError, match="pass region_vertices"):
        depth_error(small_model, np.zeros((small_model.n_vertices, 3)), sample)


def test_rigid_icp_recovers_a_known_motion(small_model):
    rng = np.random.default_rng(7)
    surface = small_model.instance(small_model.sample_alpha(rng))
    r = Rotation.from_euler("xyz", [3.0, -4.0, 2.0], degrees=True).as_matrix()
    t = np.array([2.0, -3.0, 4.0])
    moved = (surface - surface.mean(axis=0)) @ r.T + t  # the source, displaced
    rot, trans = rigid_icp(moved, surface - surface.mean(axis=0), trim=1.0)
    back = moved @ rot.T + trans
    assert np.abs(back - (surface - surface.mean(axis=0))).max() < 1e-3


def test_rigid_score_removes_a_pose_error_but_not_a_shape_error(small_model):
    rng = np.random.default_rng(8)
    alpha = small_model.sample_alpha(rng)
    sample, pose = _sample(small_model, alpha)
    scorer = SampleScorer(small_model, sample)
    # depth_offset 0: weak perspective does not know the depth (the scan is at 900 mm).
    tilted = WeakPerspectivePose.from_euler(pose.scale, 19, -2, 3, tx=pose.tx, ty=pose.ty, depth_offset=0)
    wrong_pose = tilted.to_camera(small_model.instance(alpha), sample.pixels_per_mm)
    assert scorer.score(wrong_pose).face > 1.0
    # What is left is point-to-point ICP on a scan sampled every 0.8 mm.
    assert scorer.score_rigid(wrong_pose).face < 0.15
    wrong_shape = pose.to_camera(small_model.instance(-alpha), sample.pixels_per_mm)
    assert scorer.score_rigid(wrong_shape).face > 0.5 * scorer.score(wrong_shape).face > 0.5
