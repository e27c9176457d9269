"""Registration accuracy, the prior's worth, speed against trimesh, and scaling.

On synthetic scans with complete ground truth (the foundation's typical defects, and a
``hard_`` setting with 30-40% of the face missing). A vertex is "in a hole" when its
true position has no valid scan point within 1.5 mm. The samples' landmarks are annotated
as people do (the default convention); the keys with the suffix ``_vertices`` register the
same scans from their landmark vertices seen (the old convention). Curvature landmarks
(found on the scan itself) are scored against the true vertices and registered from alone.
Prints one JSON object as its last line (keys in README.md).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from d3dmm.io.builtin import builtin_model
from d3dmm.registration.config import RegistrationConfig
from d3dmm.training.config import Config
from d3dmm.evaluation.metrics import fitted_depth, outline_band, region_masks, rmse
from d3dmm.render.renderer import set_raycast_threads
from d3dmm.io.sample import load_sample
from d3dmm.registration.batch import register_dataset
from d3dmm.registration.curvature import NoFaceError, find_landmarks
from d3dmm.registration.landmarks import LandmarkTerms
from d3dmm.registration.register import register
from d3dmm.training.synth import synthesize

HOLE_MM = 1.5


def make_data(out, identities, defects, seed):
    c = Config()
    c.data.identities, c.data.samples_per_identity, c.data.defects, c.data.seed = identities, 1, defects, seed
    synthesize(c, out, model=builtin_model(), progress=False)
    return sorted((Path(out) / "samples").glob("*.npz"))


def holes_of(sample):
    valid = sample.points[np.isfinite(sample.points[..., 2])]
    d, _ = cKDTree(valid).query(sample.vertices)
    return d > HOLE_MM


def accuracy(model, sample, vertices, holes):
    truth = trimesh.Trimesh(sample.vertices, model.triangles, process=False)
    _, surface, _ = trimesh.proximity.closest_point(truth, vertices)
    corr = np.linalg.norm(vertices - sample.vertices, axis=1)
    return {
        "observed_mm": float(surface[~holes].mean()), "holes_mm": float(surface[holes].mean()),
        "correspondence_mm": float(corr.mean()), "holes_correspondence_mm": float(corr[holes].mean()),
        "_corr": corr,
    }


def landmarks_of(sample, convention):
    """The sample's landmarks in ``convention``: as annotated (the data's), or its vertices seen."""
    return sample.landmarks if convention == "annotated" else sample.landmarks_vertices


def target_rmse(model, sample, fit):
    shape = sample.points.shape[:2]
    masks = region_masks(sample.vertices, model.triangles, model.regions, shape, sample.pixels_per_mm)
    complete = np.isfinite(sample.depth_complete)
    depth, _ = fitted_depth(fit.vertices(model), model.triangles, shape, sample.pixels_per_mm)
    face = masks["face"] & complete
    interior = face & ~outline_band(masks["surface"], 5)
    return {
        "target_rmse_face_mm": rmse(depth, sample.depth_complete, face),
        "target_rmse_face_interior_mm": rmse(depth, sample.depth_complete, interior),
        "target_rmse_facial_component_mm": rmse(depth, sample.depth_complete, masks["facial_component"] & complete),
    }


def scan_mesh(points, max_edge_mm=4.0):
    """The scan as a mesh: two triangles per 2 x 2 block of valid pixels, none across depth jumps."""
    h, w = points.shape[:2]
    valid = np.isfinite(points).all(axis=-1)
    idx = np.arange(h * w).reshape(h, w)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    va, vb, vc, vd = valid[:-1, :-1], valid[:-1, 1:], valid[1:, :-1], valid[1:, 1:]
    t1, t2 = va & vb & vc, vb & vc & vd
    faces = np.concatenate([np.stack([a[t1], c[t1], b[t1]], 1), np.stack([b[t2], c[t2], d[t2]], 1)])
    flat = np.nan_to_num(points.reshape(-1, 3))
    p = flat[faces]
    faces = faces[np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).max(axis=1) <= max_edge_mm]
    mesh = trimesh.Trimesh(flat, faces, process=False)
    mesh.remove_unreferenced_vertices()
    return mesh


def mean_of(rows):
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if not k.startswith("_")}


def p95_of(rows):
    """The 95th percentile of the correspondence error over every vertex of every scan."""
    return float(np.percentile(np.concatenate([r["_corr"] for r in rows]), 95))


def single_core():
    """Pin to one CPU and one thread everywhere (restored by the caller)."""
    old = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(old)})
    set_raycast_threads(1)
    return old


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer scans, one trimesh run (under 5 minutes)")
    args = parser.parse_args()
    n_scans, n_hard, n_trimesh, n_scaling = (6, 3, 1, 8) if args.quick else (20, 10, 3, 24)
    model = builtin_model()
    default = RegistrationConfig()
    landmark_start = RegistrationConfig(initial_fits=0)
    plain = RegistrationConfig(initial_fits=0, prior=False)
    curvature = RegistrationConfig(landmark_source="curvature")
    out = {"n_scans": n_scans, "n_vertices": model.n_vertices}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        files = make_data(tmp / "typical", n_scans, "typical", 11)
        hard_files = make_data(tmp / "hard", n_hard, "hard", 12)
        old_affinity = single_core()
        with threadpool_limits(limits=1):
            # The default convention (annotated) first, then the old one (suffix _vertices).
            for convention, suffix in (("annotated", ""), ("vertices", "_vertices")):
                for prefix, group in (("", files), ("hard_", hard_files)):
                    rows, start_rows, prior_rows, plain_rows, lm_start_rows, targets, times = [], [], [], [], [], [], []
                    for f in group:
                        s = load_sample(f)
                        holes = holes_of(s)
                        lm = landmarks_of(s, convention)
                        t = time.perf_counter()
                        r = register(model, s.points, lm, s.pixels_per_mm, default, convention=convention)
                        times.append(time.perf_counter() - t)
                        rows.append(accuracy(model, s, r.vertices, holes))
                        start_rows.append(accuracy(model, s, r.start, holes))
                        targets.append(target_rmse(model, s, r.fit))
                        if suffix:
                            continue
                        rp = register(model, s.points, lm, s.pixels_per_mm, landmark_start, convention=convention)
                        rn = register(model, s.points, lm, s.pixels_per_mm, plain, convention=convention)
                        prior_rows.append(accuracy(model, s, rp.vertices, holes))
                        plain_rows.append(accuracy(model, s, rn.vertices, holes))
                        lm_start_rows.append(accuracy(model, s, rp.start, holes))
                        out.setdefault(prefix + "invalid_fraction", []).append(s.meta["invalid_fraction"])
                    for key, value in mean_of(rows).items():
                        out[prefix + key + suffix] = value
                    out[prefix + "correspondence_p95_mm" + suffix] = p95_of(rows)
                    out[prefix + "correspondence_mm_start" + suffix] = mean_of(start_rows)["correspondence_mm"]
                    if not prefix:
                        out["s_per_scan" + suffix] = float(np.median(times))
                    if suffix:
                        continue
                    out[prefix + "invalid_fraction"] = float(np.mean(out[prefix + "invalid_fraction"]))
                    out[prefix + "holes_correspondence_mm_prior"] = mean_of(prior_rows)["holes_correspondence_mm"]
                    out[prefix + "holes_correspondence_mm_plain_nicp"] = mean_of(plain_rows)["holes_correspondence_mm"]
                    out[prefix + "holes_correspondence_mm_landmark_start"] = mean_of(lm_start_rows)["holes_correspondence_mm"]
                    out[prefix + "holes_correspondence_mm_start"] = mean_of(start_rows)["holes_correspondence_mm"]
                    out[prefix + "observed_mm_start"] = mean_of(start_rows)["observed_mm"]
                    for key, value in mean_of(targets).items():
                        out[prefix + key] = value
            # Curvature landmarks: found on every scan (typical and hard), and registration from them alone.
            tip, inner, failures, curv_rows, curv_times = [], [], 0, [], []
            for f in files + hard_files:
                s = load_sample(f)
                t = time.perf_counter()
                try:
                    found = find_landmarks(s.points, model)
                except NoFaceError:
                    failures += 1
                    continue
                curv_times.append(time.perf_counter() - t)
                truth = lambda i: s.vertices[model.landmark_ids[i]]
                tip.append(np.linalg.norm(found.points[30] - truth(30)))
                inner += [np.linalg.norm(found.points[i] - truth(i)) for i in (39, 42)]
                if f in files:
                    r = register(model, s.points, None, s.pixels_per_mm, curvature)
                    curv_rows.append(accuracy(model, s, r.vertices, holes_of(s)))
            out["curvature_nose_tip_mm"] = float(np.median(tip))
            out["curvature_inner_eye_mm"] = float(np.median(inner))
            out["curvature_failures"] = failures
            out["curvature_s_per_scan"] = float(np.median(curv_times))
            out["correspondence_mm_curvature"] = mean_of(curv_rows)["correspondence_mm"]
            out["holes_correspondence_mm_curvature"] = mean_of(curv_rows)["holes_correspondence_mm"]
            # trimesh on the same scan mesh, landmarks (the vertex-held ones: it has no outline term) and start.
            tm_rows, tm_times, ours_rows = [], [], []
            for f in files[:n_trimesh]:
                s = load_sample(f)
                holes = holes_of(s)
                r = register(model, s.points, s.landmarks, s.pixels_per_mm, default, convention="annotated")
                ours_rows.append(accuracy(model, s, r.vertices, holes))
                terms = LandmarkTerms.from_scan(model, s.points, s.landmarks, s.pixels_per_mm, "annotated")
                source = trimesh.Trimesh(r.start, model.triangles, process=False)
                target = scan_mesh(s.points)
                t = time.perf_counter()
                moved = trimesh.registration.nricp_amberg(source, target, source_landmarks=terms.ids,
                                                          target_positions=terms.targets)
                tm_times.append(time.perf_counter() - t)
                tm_rows.append(accuracy(model, s, moved, holes))
            tm = mean_of(tm_rows)
            out["trimesh_s_per_scan"] = float(np.median(tm_times))
            out["trimesh_observed_mm"] = tm["observed_mm"]
            out["trimesh_correspondence_mm"] = tm["correspondence_mm"]
            out["trimesh_holes_correspondence_mm"] = tm["holes_correspondence_mm"]
            ours = mean_of(ours_rows)
            # Ratios on the very scans trimesh ran on.
            out["correspondence_ratio_vs_trimesh"] = ours["correspondence_mm"] / tm["correspondence_mm"]
            out["holes_correspondence_ratio_vs_trimesh"] = ours["holes_correspondence_mm"] / tm["holes_correspondence_mm"]
            out["speedup_vs_trimesh"] = out["trimesh_s_per_scan"] / out["s_per_scan"]
        os.sched_setaffinity(0, old_affinity)
        set_raycast_threads(0)
        # Throughput on 1 worker (one core) and 2 workers, on the same scans. The workers
        # are started (and load the model) on a warm-up batch first, so start-up is not timed.
        make_data(tmp / "scaling", n_scaling, "typical", 13)
        register_dataset(tmp / "scaling", tmp / "warmup", n_jobs=2, progress=False)
        rates = {}
        for jobs in (1, 2):
            if jobs == 1:
                old_affinity = single_core()
            t = time.perf_counter()
            with threadpool_limits(limits=1):
                summary = register_dataset(tmp / "scaling", tmp / f"targets{jobs}", n_jobs=jobs, progress=False)
            rates[jobs] = summary["registered"] / (time.perf_counter() - t)
            if jobs == 1:
                os.sched_setaffinity(0, old_affinity)
                set_raycast_threads(0)
        out["speedup_2_workers"] = rates[2] / rates[1]
        out["scans_per_s_1_worker"] = rates[1]
        out["scans_per_s_2_workers"] = rates[2]
    out["prior_over_plain_holes"] = out["holes_correspondence_mm_prior"] / out["holes_correspondence_mm_plain_nicp"]
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}))


if __name__ == "__main__":
    main()
