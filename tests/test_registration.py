import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from d3dmm.registration.config import RegistrationConfig
from d3dmm.training.config import Config
from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.core.mesh import vertex_normals
from d3dmm.render.renderer import MeshRenderer
from d3dmm.io.sample import load_sample
from d3dmm.io.targets import load_target
from d3dmm.registration.batch import register_dataset
from d3dmm.registration.fit import fit_model
from d3dmm.registration.lift import lift_landmarks
from d3dmm.registration.nicp import NICPSystem
from d3dmm.registration.register import register
from d3dmm.training.faces import IdentitySource
from d3dmm.training.synth import synthesize


def test_nicp_step_matches_dense_reference():
    mesh = trimesh.creation.icosphere(2, 10.0)
    rng = np.random.default_rng(0)
    system = NICPSystem(mesh.vertices, mesh.faces, gamma=0.5)
    n = len(mesh.vertices)
    w2 = rng.uniform(0, 2, n)
    targets = mesh.vertices + rng.normal(size=mesh.vertices.shape)
    alpha = 0.7
    # The cost written out densely: stiffness over edges with G = diag(1, 1, 1, gamma), data per vertex.
    g = np.array([1.0, 1.0, 1.0, 0.5])
    k = np.zeros((4 * len(system.edges), 4 * n))
    for e, (i, j) in enumerate(system.edges):
        for c in range(4):
            k[4 * e + c, 4 * i + c], k[4 * e + c, 4 * j + c] = g[c], -g[c]
    d = np.zeros((n, 4 * n))
    for i in range(n):
        d[i, 4 * i : 4 * i + 4] = system.vh[i]
    dense = alpha**2 * k.T @ k + d.T @ (w2[:, None] * d)
    assert np.abs(system.matrix(alpha, w2).toarray() - dense).max() < 1e-12
    u = (targets - system.centre) / system.unit
    x = np.linalg.solve(dense, d.T @ (w2[:, None] * u))
    reference = (d @ x) * system.unit + system.centre
    assert np.abs(system.solve(alpha, w2, targets, rtol=1e-12, max_cg=100) - reference).max() < 1e-8
    # The same step set up in a rotated frame, preconditioned by another system's factor
    # (the unrotated mesh's, unit weights, other stiffness): the same deformed vertices.
    rotation = WeakPerspectivePose.from_euler(1.0, 25, -10, 5).rotation
    rotated = NICPSystem(mesh.vertices, mesh.faces, gamma=0.5, rotation=rotation)
    other = NICPSystem(mesh.vertices, mesh.faces, gamma=0.5)
    other.factor(2.0, np.ones(n))
    rotated.adopt_factor(other._factor)
    assert np.abs(rotated.solve(alpha, w2, targets, rtol=1e-12, max_cg=200) - reference).max() < 1e-8
    assert rotated.factorisations == 0


def test_lift_drops_landmarks_in_holes():
    points = np.full((20, 20, 3), np.nan)
    points[:, :10] = [1.0, 2.0, 500.0]
    lm = np.full((68, 2), np.nan)
    lm[0], lm[1], lm[2] = (4, 5), (15, 5), (40, 40)
    out = lift_landmarks(points, lm)
    np.testing.assert_allclose(out[0], [1, 2, 500])
    assert np.isnan(out[1]).all() and np.isnan(out[2]).all() and np.isnan(out[3]).all()


def test_model_fit_recovers_shape_and_similarity(small_model):
    m = small_model
    rng = np.random.default_rng(4)
    alpha = m.sample_alpha(rng)
    pose = WeakPerspectivePose.from_euler(1.0, 20, -10, 5, 30, 40, 900)
    truth = pose.to_camera(m.instance(alpha), 1.0)
    fit = fit_model(m, np.arange(m.n_vertices), truth, lam=1e-6, iterations=6)
    assert np.abs(fit.vertices(m) - truth).max() < 1e-4
    np.testing.assert_allclose(fit.pose(1.0).full_vector, pose.full_vector, atol=1e-5)


def test_point_to_plane_fit_ignores_sliding_along_the_surface(small_model):
    # Targets slid 0.5 mm along the true tangent planes, all one way (as matches slide
    # with a misplaced start): point-to-point follows them,
    # point-to-plane (with a small tangential weight) finds the true shape and pose.
    m = small_model
    rng = np.random.default_rng(5)
    pose = WeakPerspectivePose.from_euler(1.0, 15, -5, 3, 20, 10, 700)
    truth = pose.to_camera(m.instance(m.sample_alpha(rng)), 1.0)
    normals = vertex_normals(truth, m.triangles)
    slide = np.tile([1.0, 0.5, 0.0], (len(truth), 1))
    slide -= np.sum(slide * normals, axis=1)[:, None] * normals
    slide *= 0.5 / np.linalg.norm(slide, axis=1, keepdims=True)
    ids = np.arange(m.n_vertices)
    point = fit_model(m, ids, truth + slide, lam=1e-3, iterations=8)
    plane = fit_model(m, ids, truth + slide, lam=1e-3, iterations=8, normals=normals, tangent_weight=1e-4)
    err_point = np.linalg.norm(point.vertices(m) - truth, axis=1).mean()
    err_plane = np.linalg.norm(plane.vertices(m) - truth, axis=1).mean()
    assert err_plane < 0.02
    assert err_point > 0.4


def test_prior_fills_a_cut_out_region_better_than_stiffness(default_model):
    # Out-of-span faces (procedural, with detail relief), a disc of the cheek cut out of the
    # scan; the same landmark-only start. In-loop fits use all components here: a cheek
    # is smooth, so stiffness alone is a strong rival there.
    m = default_model
    ppm = 4.0
    ratios = []
    for seed in (77, 78):
        face = IdentitySource(m, seed=seed, detail_mm=0.3).identity(0).vertices
        pose = WeakPerspectivePose.from_euler(ppm, 10, -5, 3, tx=400, ty=450, depth_offset=800)
        truth = pose.to_camera(face, ppm)
        points, lm = _scan_of(m, truth, ppm, (900, 800))
        centre = 0.5 * (truth[m.landmark_ids[3], :2] + truth[m.landmark_ids[31], :2])
        yy, xx = np.mgrid[: points.shape[0], : points.shape[1]]
        points[np.hypot((xx + 0.5) / ppm - centre[0], (yy + 0.5) / ppm - centre[1]) < 18] = np.nan
        valid = points[np.isfinite(points[..., 2])]
        holes = cKDTree(valid).query(truth)[0] > 1.5
        assert holes.sum() > 200
        errors = {}
        for prior in (True, False):
            config = RegistrationConfig(initial_fits=0, prior=prior, prior_components=m.n_components)
            r = register(m, points, lm, ppm, config, convention="vertices")
            errors[prior] = np.linalg.norm(r.vertices - truth, axis=1)[holes].mean()
        ratios.append(errors[True] / errors[False])
    assert np.mean(ratios) <= 0.8


def _scan_of(model, vertices_camera, ppm, size):
    r = MeshRenderer(vertices_camera, model.triangles).render(size[0], size[1], ppm, shade=False)
    lm = vertices_camera[model.landmark_ids, :2] * ppm
    return r.points, lm


def test_rigidly_moved_template_registers_exactly(small_model):
    # The scan is the moved template rendered at 6 px/mm. What is left is the sampling:
    # a vertex sits on a crease between facets, and the normal from neighbouring pixels
    # mixes the facets, so matches there are off by up to a few hundredths of a mm.
    m = small_model
    ppm = 6.0
    pose = WeakPerspectivePose.from_euler(ppm, 12, -6, 4, tx=560, ty=600, depth_offset=800)
    truth = pose.to_camera(m.mean, ppm)
    points, lm = _scan_of(m, truth, ppm, (1200, 1120))
    config = RegistrationConfig(initial_fits=4, landmark_weight=[1.5, 0.5, 0.0], cg_tolerance=1e-8, fit_landmark_weight=3)
    r = register(m, points, lm, ppm, config, convention="vertices")
    err = np.linalg.norm(r.vertices - truth, axis=1)
    assert np.median(err) < 5e-3
    assert err[r.observed].max() < 0.05
    target_err = np.linalg.norm(r.fit.vertices(m) - truth, axis=1)
    assert np.median(target_err) < 5e-3
    np.testing.assert_allclose(r.pose.full_vector, pose.full_vector, atol=5e-3)


@pytest.mark.parametrize(
    "change, message",
    [
        ("empty", "no valid pixel"),
        ("metres", "metres instead of millimetres"),
        ("few_landmarks", "only 3 usable"),
    ],
)
def test_bad_scans_are_refused(small_model, change, message):
    m = small_model
    pose = WeakPerspectivePose.from_euler(1.5, 0, 0, 0, tx=120, ty=130, depth_offset=800)
    truth = pose.to_camera(m.mean, 1.5)
    points, lm = _scan_of(m, truth, 1.5, (260, 240))
    if change == "empty":
        points[:] = np.nan
    elif change == "metres":
        points = points / 1000.0
    else:
        keep = np.zeros(68, bool)
        keep[[30, 36, 45]] = True
        lm[~keep] = np.nan
    with pytest.raises(ValueError, match=message):
        register(m, points, lm, 1.5, convention="vertices")


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory, small_model):
    c = Config()
    c.data.identities, c.data.samples_per_identity = 3, 1
    c.data.height, c.data.width, c.data.pixels_per_mm = 240, 320, 0.9
    c.data.landmarks = "vertices"  # registration's accuracy with exact landmarks (annotated: test_contour)
    out = tmp_path_factory.mktemp("regdata")
    synthesize(c, out, model=small_model, progress=False)
    return out


def test_batch_isolates_failures_and_resumes(tiny_dataset, tmp_path):
    data = tmp_path / "data"
    import shutil

    shutil.copytree(tiny_dataset, data)
    (data / "samples" / "000001.npz").write_bytes(b"not an npz")
    out = tmp_path / "targets"
    summary = register_dataset(data, out, progress=False)
    assert summary["registered"] == 2 and summary["failed"] == 1
    assert "000001.npz" in summary["failures"][0]["sample"] and "not a readable .npz" in summary["failures"][0]["error"]
    assert json.loads((out / "summary.json").read_text())["failed"] == 1
    t0 = load_target(out / "targets" / "000000.npz")
    s0 = load_sample(data / "samples" / "000000.npz")
    # The registered template lies on the scan where observed.
    assert t0.observed.mean() > 0.5 and t0.meta["scan_residual_mm"] < 0.6
    assert np.linalg.norm(t0.vertices - s0.vertices, axis=1).mean() < 4.0
    stamp = (out / "targets" / "000000.npz").stat().st_mtime_ns
    shutil.copy(tiny_dataset / "samples" / "000001.npz", data / "samples" / "000001.npz")
    again = register_dataset(data, out, progress=False)
    assert again["skipped_existing"] == 2 and again["registered"] == 1 and again["failed"] == 0
    # The means cover the earlier run's targets as well as this run's.
    residuals = [load_target(out / "targets" / f"{i:06d}.npz").meta["scan_residual_mm"] for i in range(3)]
    assert again["targets"] == 3 and again["mean_scan_residual_mm"] == pytest.approx(np.mean(residuals))
    assert (out / "targets" / "000000.npz").stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="other data, model or settings"):
        register_dataset(data, out, config=RegistrationConfig(prior=False), progress=False)


def test_batch_on_a_local_dask_cluster(tiny_dataset, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        summary = register_dataset(tiny_dataset, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    assert summary["registered"] == 3 and summary["failed"] == 0
    local = register_dataset(tiny_dataset, tmp_path / "local", progress=False)
    a = load_target(tmp_path / "dask" / "targets" / "000002.npz")
    b = load_target(tmp_path / "local" / "targets" / "000002.npz")
    assert local["registered"] == 3
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-6)


def test_missing_manifest_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="manifest.json: no such file"):
        register_dataset(tmp_path, tmp_path / "out", progress=False)


def test_nicp_steps_can_be_watched_and_stopped(small_model):
    from d3dmm.registration.landmarks import LandmarkTerms
    from d3dmm.registration.register import _ScanFit, nicp_steps, start_fit
    from d3dmm.registration.scan import Matching, Scan

    m = small_model
    ppm = 2.0
    pose = WeakPerspectivePose.from_euler(ppm, 8, -4, 2, tx=200, ty=220, depth_offset=800)
    truth = pose.to_camera(m.instance(m.std[:5]), ppm)
    points, lm = _scan_of(m, truth, ppm, (440, 400))
    c = RegistrationConfig(stiffness=[2.0, 0.5], landmark_weight=[1.0, 0.0], iterations_per_level=3)
    terms = LandmarkTerms.from_scan(m, points, lm, ppm, "vertices")
    scan, matching = Scan(points, border_px=c.border_px), Matching(10.0, 45.0, reject_border=True, point_to_plane=False)
    scan_fit = _ScanFit(m, terms, c)
    fit = start_fit(m, scan, scan_fit, matching, c)
    before = np.linalg.norm(fit.vertices(m) - truth, axis=1).mean()
    steps = list(nicp_steps(m, scan, fit, scan_fit, matching, c))
    assert [(s.level, s.iteration) for s in steps] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    assert [s.diagnostics["stiffness"] for s in steps] == [2.0] * 3 + [0.5] * 3
    assert np.linalg.norm(steps[-1].vertices - truth, axis=1).mean() < before
    # Stopped after two steps: nothing more is computed.
    gen = nicp_steps(m, scan, fit, scan_fit, matching, c)
    first_two = [next(gen), next(gen)]
    gen.close()
    np.testing.assert_array_equal(first_two[1].vertices, steps[1].vertices)
