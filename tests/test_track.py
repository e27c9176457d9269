"""Video tracking (issue 25): the synthetic video, the tracker's parts, the command's outputs and resume."""

import json

import cv2
import numpy as np
import pytest

from d3dmm.core.pose import WeakPerspectivePose
from d3dmm.optim import ridge
from d3dmm.track.adapt import AdaptiveStage, OnlineRidge, pooled
from d3dmm.track.failure import FEATURES, FailureCheck
from d3dmm.track.frames import FrameSource
from d3dmm.track.identity import RunningIdentity
from d3dmm.track.lowrank import LowRankRegressor
from d3dmm.track.pnp import camera_matrix, perspective_pose
from d3dmm.track.smoothing import PoseFilter
from d3dmm.fit.regressor import LinearRegressor


def test_rank_one_updates_equal_the_batch_ridge_solution():
    rng = np.random.default_rng(0)
    z, y = rng.normal(size=(80, 25)), rng.normal(size=(80, 6))
    online = OnlineRidge(25, 6, lam=0.7)
    for chunk in np.array_split(np.arange(80), 7):  # one row at a time inside, chunks of any size outside
        online.partial_fit(z[chunk], y[chunk])
    batch = ridge.solve(z.T @ z, z.T @ y, 0.7)
    np.testing.assert_allclose(online.coef_, batch, rtol=0, atol=1e-8)
    np.testing.assert_allclose(online.inverse_, np.linalg.inv(z.T @ z + 0.7 * np.eye(25)), rtol=0, atol=1e-8)
    assert online.n_samples_ == 80


def test_the_adaptive_stage_learns_what_the_trained_stage_misses():
    rng = np.random.default_rng(1)
    n_shape, n_lm, channels, cells = 2, 3, 4, 2
    d = n_lm * (cells * channels + 2)
    base = LinearRegressor(rng.normal(size=(d, n_shape + 6)) * 0.01, np.zeros(n_shape + 6))
    stage = AdaptiveStage(base, n_shape, n_lm, channels, lam=1e-6)
    x = rng.normal(size=(200, d))
    truth = rng.normal(size=(n_lm * (channels + 2), 6))
    target = base.predict(x)[:, n_shape:] + pooled(x, n_lm, channels) @ truth
    stage.learn(x, target)
    np.testing.assert_allclose(stage.predict(x)[:, n_shape:], target, atol=1e-5)
    np.testing.assert_array_equal(stage.predict(x)[:, :n_shape], base.predict(x)[:, :n_shape])
    keep = np.r_[np.zeros(n_shape, bool), np.ones(6, bool)]
    assert stage.masked(keep).ridge is stage.ridge  # the pose-only copy adapts with it


def test_a_pose_only_stage_computes_its_pose_outputs_alone_and_the_same():
    from d3dmm.track.lowrank import OutputSubset

    rng = np.random.default_rng(3)
    keep = np.r_[np.zeros(6, bool), np.ones(6, bool)]
    x = rng.normal(size=(4, 50))
    for stage in (LinearRegressor(rng.normal(size=(50, 12)).astype(np.float32), rng.normal(size=12)),
                  LowRankRegressor.of(LinearRegressor(rng.normal(size=(50, 12)), rng.normal(size=12)), 4)):
        subset = OutputSubset(stage, keep)
        assert subset.w.shape[1] == 6  # only the pose columns are kept (and multiplied)
        # The masked stage's updates, to single precision's rounding.
        np.testing.assert_allclose(subset.predict(x), stage.masked(keep).predict(x), rtol=0, atol=1e-5)
        np.testing.assert_allclose(subset.predict(x[0]), stage.masked(keep).predict(x[0]), rtol=0, atol=1e-5)


def test_pooled_features_sum_each_landmarks_cells():
    x = np.arange(2 * (3 * 2 + 2), dtype=float)  # 2 landmarks, 3 cells of 2 channels, then 4 residuals
    np.testing.assert_array_equal(pooled(x, 2, 2), [0 + 2 + 4, 1 + 3 + 5, 6 + 8 + 10, 7 + 9 + 11, 12, 13, 14, 15])


def test_the_running_identity_is_the_posterior_of_the_frames():
    rng = np.random.default_rng(2)
    truth = np.array([1.0, -0.5, 0.2])
    identity = RunningIdentity(3, settle_std=0.12, min_frames=12, min_frame_std=0.3)
    frames = truth + rng.normal(0, 0.5, size=(60, 3))
    settled_at = None
    for i, f in enumerate(frames):
        identity.add(f)
        if settled_at is None and identity.settled:
            settled_at = i + 1
    var = np.maximum(frames.var(axis=0, ddof=1), 0.09)
    np.testing.assert_allclose(identity.std, 1 / np.sqrt(1 + 60 / var), rtol=1e-12)
    np.testing.assert_allclose(identity.mean, (60 / var) * frames.mean(0) / (1 + 60 / var), rtol=1e-12)
    assert settled_at is not None and 12 <= settled_at <= 60
    assert np.abs(identity.mean - truth).max() < 0.25


def test_the_failure_check_learns_saves_and_refuses_another_format(tmp_path):
    from d3dmm.training.track_check import learn_check

    rng = np.random.default_rng(3)
    failed = rng.uniform(size=400) < 0.3
    x = rng.normal(size=(400, len(FEATURES))) + np.where(failed, 2.0, 0.0)[:, None] * np.eye(len(FEATURES))[3]
    check = learn_check(x, failed)
    assert check.report["train_accuracy"] > 0.8
    # Newton's method reached the penalised optimum: the gradient is zero.
    z = np.column_stack([(x - check.mean) / check.scale, np.ones(len(x))])
    w = np.where(failed, 0.5 / failed.mean(), 0.5 / (1 - failed.mean()))
    p = check.probability(x)
    gradient = z.T @ (w * (failed - p)) - np.r_[check.coef, 0.0]
    assert np.abs(gradient).max() < 1e-6
    check.save(tmp_path / "check.npz")
    loaded = FailureCheck.load(tmp_path / "check.npz")
    np.testing.assert_array_equal(loaded.probability(x), check.probability(x))
    meta = json.dumps({"format_version": 9, "features": list(FEATURES)})
    np.savez(tmp_path / "bad.npz", coef=check.coef, intercept=0.0, mean=check.mean, scale=check.scale, meta=meta)
    with pytest.raises(ValueError, match=r"bad\.npz: field 'format_version' is 9; this d3dmm reads failure check 1"):
        FailureCheck.load(tmp_path / "bad.npz")


def test_a_low_rank_stage_of_full_rank_is_the_stage():
    rng = np.random.default_rng(4)
    w = rng.normal(size=(40, 3)) @ rng.normal(size=(3, 8))  # rank 3
    stage = LinearRegressor(w, rng.normal(size=8))
    x = rng.normal(size=(5, 40))
    np.testing.assert_allclose(LowRankRegressor.of(stage, 3).predict(x), stage.predict(x), rtol=1e-4, atol=1e-4)
    assert LowRankRegressor.of(stage, 8) is stage


def test_the_failure_checks_features_are_their_definitions():
    from types import SimpleNamespace

    from d3dmm.track.tracker import FrameFit, Tracker, stage_steps

    rng = np.random.default_rng(7)
    fitted = np.full((68, 2), np.nan)
    fitted[17:] = rng.uniform(-20, 330, size=(51, 2))  # a few outside the 320 x 240 image
    detected = fitted + rng.normal(0, 3, size=fitted.shape)
    detected[30:34] = np.nan
    previous = WeakPerspectivePose.from_euler(0.3, 10.0, -5.0, 2.0, tx=150, ty=120)
    now = WeakPerspectivePose.from_euler(0.35, 14.0, -3.0, 1.0, tx=152, ty=121)
    history = np.array([previous.full_vector, now.full_vector - [0, 0.01, 0.02, 0, 0, 0, 0], now.full_vector])
    estimates = rng.normal(0, 5, size=(5, 60, 2))
    steps = stage_steps(estimates, 96)
    tracker = SimpleNamespace(previous=FrameFit(0, "tracked", raw_pose=previous))
    features = Tracker._features(tracker, detected, fitted, steps, SimpleNamespace(history_pose=history, pose=now),
                                 (240, 320))
    known = fitted[17:]
    both = np.isfinite(detected).all(axis=1) & np.isfinite(fitted).all(axis=1)
    size = np.ptp(known, axis=0).max()
    delta = now.rotation @ previous.rotation.T
    expected = [np.sqrt(np.mean(np.sum((estimates[4] - estimates[3]) ** 2, axis=1))) / 96,
                np.sqrt(np.mean(np.sum((detected[both] - fitted[both]) ** 2, axis=1))) / size,
                np.linalg.norm(history[2, 1:4] - history[1, 1:4]),
                np.degrees(np.arccos((np.trace(delta) - 1) / 2)), abs(now.log_scale - previous.log_scale),
                np.sqrt(np.mean(np.sum((estimates[1] - estimates[0]) ** 2, axis=1))) / 96,
                np.mean((known < 0).any(axis=1) | (known[:, 0] >= 320) | (known[:, 1] >= 240))]
    assert len(features) == len(FEATURES) and 0 < expected[-1] < 1
    np.testing.assert_allclose(features, expected, rtol=1e-12, atol=1e-12)
    assert len(steps) == 4


def test_the_perspective_pose_recovers_a_known_head_pose():
    rng = np.random.default_rng(5)
    points = rng.normal(0, 40, size=(40, 3))
    camera = camera_matrix(640, 480, 800.0)
    truth = WeakPerspectivePose.from_euler(1.0, 25.0, -10.0, 5.0)
    cam = points @ truth.rotation.T + [10.0, -5.0, 600.0]
    image = cam[:, :2] / cam[:, 2:] * 800.0 + camera[:2, 2]
    pose = perspective_pose(points, image, camera)
    np.testing.assert_allclose([pose["yaw_deg"], pose["pitch_deg"], pose["roll_deg"]], [25.0, -10.0, 5.0], atol=1e-4)
    np.testing.assert_allclose(pose["t_mm"], [10.0, -5.0, 600.0], atol=1e-3)
    with pytest.raises(ValueError, match=r"--focal-px: expected a positive focal length in pixels, got -1"):
        camera_matrix(640, 480, -1)


def test_the_pose_filter_follows_a_steady_turn_without_lag_and_shrinks_noise():
    rng = np.random.default_rng(6)
    f = PoseFilter(0.5, 0.15)
    yaw = np.arange(200) * 0.5
    out, noisy = [], []
    for y in yaw:
        pose = WeakPerspectivePose.from_euler(1.5, y * 0 + 0.0, 0.0, 0.0, tx=300 + y, ty=200)
        observed = WeakPerspectivePose(pose.log_scale, pose.rotvec, pose.tx + rng.normal(0, 1.0), pose.ty)
        noisy.append(observed.tx)
        out.append(f.update(observed).tx)
    err = np.array(out[50:]) - (300 + yaw[50:])
    assert abs(err.mean()) < 0.15  # no lag on a constant velocity
    assert err.std() < 0.8 * (np.array(noisy[50:]) - (300 + yaw[50:])).std()


def test_frame_sources_refuse_what_is_not_a_video_of_one_size(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "000000.png"), np.zeros((48, 64, 3), np.uint8))
    cv2.imwrite(str(frames / "000001.png"), np.zeros((50, 64, 3), np.uint8))
    source = FrameSource(frames)
    assert source.size == (64, 48) and len(source) == 2
    with pytest.raises(ValueError, match=r"000001\.png is 64x50 px, the first frame 64x48; every frame must have one size"):
        list(source.frames())
    (frames / "notes.txt").write_text("hello")
    with pytest.raises(ValueError, match=r"frames: not image files: notes\.txt \(a frame directory holds images only"):
        FrameSource(frames)
    (tmp_path / "clip.mp4").write_bytes(b"not a video")
    with pytest.raises(ValueError, match=r"clip\.mp4: not a video OpenCV can open"):
        FrameSource(tmp_path / "clip.mp4")
    with pytest.raises(ValueError, match=r"missing: no such video file or frame directory"):
        FrameSource(tmp_path / "missing")


def test_the_synthetic_video_moves_as_planned():
    from d3dmm.training.video import YAW_SWEEP_DEG, _ranges, frame_truth

    n = 300
    truths = [frame_truth(i, n, 640, 480, 1.5, 0) for i in range(n)]
    yaw = np.array([t.pose.euler[0] for t in truths])
    pitch = np.array([t.pose.euler[1] for t in truths])
    assert yaw.max() > YAW_SWEEP_DEG - 0.5 and yaw.min() < -YAW_SWEEP_DEG + 0.5
    assert pitch.max() > 10 and pitch.min() < -10
    assert np.abs(np.diff(yaw)).max() < 3.0  # smooth: at most a few degrees a frame
    events = _ranges(n)
    away = range(*events["away"])
    assert all(truths[i].pose.tx - 180 * truths[i].pose.scale > 640 for i in away)  # the face is out of the picture
    occluded = [i for i in range(n) if truths[i].occluder is not None]
    assert occluded == [i for a, b in events["occluded"] for i in range(a, b)]
    assert [i for i in range(n) if truths[i].blur_px > 0] == events["blurred"]


@pytest.mark.slow
def test_the_synthetic_video_is_written_resumably_with_its_truth(tmp_path, small_model):
    from d3dmm.training.video import read_truth, synthesize_video

    out = tmp_path / "video"
    synthesize_video(out, small_model, n_frames=70, width=160, height=120, pixels_per_mm=0.4, progress=False)
    first = (out / "frames" / "000010.png").read_bytes()
    (out / "frames" / "000010.png").unlink()
    synthesize_video(out, small_model, n_frames=70, width=160, height=120, pixels_per_mm=0.4, progress=False)
    assert (out / "frames" / "000010.png").read_bytes() == first  # remade the same
    truth = read_truth(out)
    assert truth["landmarks"].shape == (70, 68, 2) and len(list((out / "frames").iterdir())) == 70
    with pytest.raises(ValueError, match=r"video\.json: this directory holds a video made with other settings"):
        synthesize_video(out, small_model, n_frames=71, width=160, height=120, pixels_per_mm=0.4, progress=False)


def test_the_joint_landmark_fit_of_one_view_is_the_landmark_fit(small_model):
    from d3dmm.fit.joint import landmark_joint_fit
    from d3dmm.fit.landmark_fit import landmark_linear_fit, mean_shape_fit

    m = small_model
    rng = np.random.default_rng(7)
    alpha = np.zeros(m.n_components)
    alpha[:8] = rng.normal(size=8) * m.std[:8]
    pose = WeakPerspectivePose.from_euler(2.0, 20.0, -5.0, 3.0, 160.0, 120.0)
    lm = np.full((68, 2), np.nan)
    ids = m.defined_landmarks
    lm[ids] = pose.project(m.instance(alpha)[m.landmark_ids[ids]]) + rng.normal(0, 1.0, size=(len(ids), 2))
    sigma = 2.0
    start = mean_shape_fit(m, lm)[1]
    single, single_pose = landmark_linear_fit(m, lm, lam=(sigma * start.scale) ** 2, n_components=8, pose=start,
                                              iterations=30)
    joint, poses = landmark_joint_fit(m, [lm], sigma, 8, iterations=30)
    np.testing.assert_allclose(joint, single, atol=1e-6)
    np.testing.assert_allclose(poses[0].vector, single_pose.vector, atol=1e-8)


def test_more_views_of_one_face_pin_its_shape_down(small_model):
    from d3dmm.fit.joint import landmark_joint_fit

    m = small_model
    rng = np.random.default_rng(8)
    alpha = np.zeros(m.n_components)
    alpha[:10] = rng.normal(size=10) * m.std[:10]
    ids = m.defined_landmarks
    views = []
    for yaw in (0.0, -30.0, 30.0, -15.0, 15.0):
        pose = WeakPerspectivePose.from_euler(2.0, yaw, 0.0, 0.0, 160.0, 120.0)
        lm = np.full((68, 2), np.nan)
        lm[ids] = pose.project(m.instance(alpha)[m.landmark_ids[ids]]) + rng.normal(0, 1.5, size=(len(ids), 2))
        views.append(lm)
    err = [np.linalg.norm(landmark_joint_fit(m, views[:k], 0.75, 10)[0] - alpha) for k in (1, 3, 5)]
    single = np.mean([np.linalg.norm(landmark_joint_fit(m, [v], 0.75, 10)[0] - alpha) for v in views[:3]])
    assert err[1] < 0.8 * single and err[2] < err[1]
    _, poses = landmark_joint_fit(m, views[:3], 0.75, 10)
    np.testing.assert_allclose([p.euler[0] for p in poses], [0.0, -30.0, 30.0], atol=2.0)


@pytest.fixture(scope="module")
def tracked_video(tmp_path_factory, small_model):
    """A small fitter, its failure check and a short synthetic video of the fitter's face size."""
    from d3dmm.training.config import CascadeConfig, Config
    from d3dmm.training.synth import synthesize
    from d3dmm.training.track_check import learn_check, training_fits
    from d3dmm.training.train import load_training_set, train_fitter
    from d3dmm.training.video import synthesize_video

    root = tmp_path_factory.mktemp("track")
    c = Config()
    c.data.identities, c.data.samples_per_identity = 8, 2
    c.data.height, c.data.width, c.data.pixels_per_mm = 240, 320, 0.9
    synthesize(c, root / "ds", model=small_model, progress=False)
    samples, targets = load_training_set(root / "ds", progress=False)
    config = CascadeConfig(stages=2, augmentations=2, detector_stages=2, detector_perturbations=2, min_identities=3,
                           start="landmark_contour_fit")
    fitter, _ = train_fitter(small_model, samples, targets, config, progress=False)
    fitter.save(root / "fitter.npz")
    synthesize_video(root / "video", small_model, n_frames=70, width=320, height=240, pixels_per_mm=0.9,
                     progress=False)
    check = learn_check(*training_fits(fitter, seeds=(101,), n_frames=60, progress=False))
    return root, fitter, check


@pytest.mark.slow
def test_an_interrupted_track_resumes_to_the_same_rows(tracked_video, tmp_path):
    from d3dmm.track.run import read_track_csv, track
    from d3dmm.track.tracker import Tracker

    root, fitter, check = tracked_video
    frames = root / "video" / "frames"
    full = track(FrameSource(frames), tmp_path / "full", Tracker(fitter, check=check), progress=False, overlay=False)
    assert full["frames"] == 70 and (tmp_path / "full" / "angles.png").is_file()

    class Interrupted(FrameSource):
        def frames(self, start=0):
            for i, image in super().frames(start):
                if i == 25:
                    raise KeyboardInterrupt
                yield i, image

    with pytest.raises(KeyboardInterrupt):
        track(Interrupted(frames), tmp_path / "resumed", Tracker(fitter, check=check), progress=False, overlay=False)
    assert len((tmp_path / "resumed" / "track.csv").read_text().splitlines()) == 1 + 25  # every row written is kept
    resumed = track(FrameSource(frames), tmp_path / "resumed", Tracker(fitter, check=check), progress=False,
                    overlay=False)
    a, b = read_track_csv(tmp_path / "full" / "track.csv"), read_track_csv(tmp_path / "resumed" / "track.csv")
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_allclose(a[1], b[1], atol=1e-3)  # the CSV's decimals
    assert resumed["lost_ranges"] == full["lost_ranges"]


@pytest.mark.slow
def test_the_track_command_writes_its_outputs_and_finds_the_face_again(tracked_video, tmp_path, capsys, monkeypatch):
    from d3dmm.cli.main import main
    from d3dmm.training import track_check
    from d3dmm.training.video import read_truth

    root, fitter, check = tracked_video
    monkeypatch.setattr(track_check, "default_check", lambda path, fitter, progress=True: check)
    out = tmp_path / "out"
    assert main(["track", str(root / "video" / "frames"), "--out", str(out), "--fitter", str(root / "fitter.npz")]) == 0
    summary = json.loads((out / "track.json").read_text())
    assert {p.name for p in out.iterdir()} >= {"track.csv", "track.json", "angles.png", "state.json"}
    assert (out / "overlay.mp4").is_file() or (out / "overlay").is_dir()
    header = (out / "track.csv").read_text().splitlines()[0].split(",")
    assert header[:8] == ["frame", "yaw_deg", "pitch_deg", "roll_deg", "tx", "ty", "scale", "redetected"]
    assert header[8:10] == ["x0", "y0"] and len(header) == 8 + 136
    assert len(read_truth(root / "video")["frame"]) == summary["frames"] == 70
    away = set(range(*json.loads((root / "video" / "video.json").read_text())["events"]["away"]))
    lost = {f for a, b in summary["lost_ranges"] for f in range(a, b + 1)}
    # The face's absence is said frame by frame (this small fitter's check notices within 2 frames),
    # and after it comes back the face is tracked again.
    assert len(away & lost) >= len(away) - 2
    assert any(r["status"] != "lost" for r in summary["per_frame"] if r["frame"] > max(away))
    assert all("perspective" in r for r in summary["per_frame"] if r["status"] != "lost")
    assert main(["track", str(root / "video" / "nothing"), "--out", str(tmp_path / "o2")]) == 2
    assert "nothing: no such video file or frame directory" in capsys.readouterr().err


@pytest.mark.slow
def test_fit_joint_shares_one_shape_and_poses_each_view(tracked_video, small_model, tmp_path, capsys):
    from d3dmm.cli.main import main
    from d3dmm.training.config import DataConfig
    from d3dmm.training.joint_views import VIEW_PLAN, view_sets

    root, fitter, _ = tracked_video
    data = DataConfig(seed=9, samples_per_identity=len(VIEW_PLAN), height=240, width=320, pixels_per_mm=0.9)
    views = next(view_sets(small_model, 1, 3, data=data))
    results = fitter.fit_joint([v.image for v in views], landmarks=[v.landmarks for v in views])
    assert len(results) == 3
    np.testing.assert_array_equal(results[0].alpha, results[2].alpha)
    yaw = [r.pose.euler[0] for r in results]
    single = [fitter.fit(v.image, landmarks=v.landmarks).pose.euler[0] for v in views]
    assert yaw[1] < yaw[0] < yaw[2]  # -30, 0, +30 degrees
    truth = np.array([p[0] for p in VIEW_PLAN[:3]])
    assert np.abs(np.array(yaw) - truth).mean() <= np.abs(np.array(single) - truth).mean() + 2.0
    for k, v in enumerate(views):
        cv2.imwrite(str(tmp_path / f"v{k}.png"), np.ascontiguousarray(v.image[..., ::-1]))
    with pytest.raises(SystemExit):  # an argparse error: --joint takes the images given
        main(["fit", "--joint"])
    assert main(["fit", "--joint", str(tmp_path / "v0.png"), "--out", str(tmp_path / "o"), "--fitter",
                 str(root / "fitter.npz")]) == 2
    assert "--joint: expected at least 2 images of one face, got 1" in capsys.readouterr().err


def test_detect_every_is_checked():
    from d3dmm.track.tracker import Tracker

    with pytest.raises(ValueError, match="detect_every: expected 1 to 100 frames, got 0"):
        Tracker(None, detect_every=0)


@pytest.mark.slow
def test_with_detect_every_2_the_settled_tracker_runs_the_landmark_detector_every_other_frame(tracked_video):
    from d3dmm.track.tracker import Tracker

    root, fitter, check = tracked_video
    tracker = Tracker(fitter, check=check, detect_every=2)
    follow, ran = tracker._follow, []
    tracker._follow = lambda image: ran.append(True) or follow(image)
    skipped = []
    for i, image in FrameSource(root / "video" / "frames").frames():
        before = len(ran)
        fit = tracker.step(i, image)
        skipped.append(fit.status == "tracked" and len(ran) == before)
    assert sum(skipped) >= 10
    assert not any(a and b for a, b in zip(skipped, skipped[1:]))  # never two frames in a row without it


@pytest.mark.slow
def test_track_method_aam_adapt_adapts_the_aam_update_matrix_and_only_then(tracked_video, tmp_path, monkeypatch):
    from d3dmm.aam import make_fitter, save_aam
    from d3dmm.cli.main import main
    from d3dmm.track import aam_path
    from d3dmm.track.aam_adapt import AdaptiveUpdate
    from d3dmm.training.aam import build_aam, load_aam_images
    from d3dmm.training.config import AAMConfig

    root, fitter, check = tracked_video
    images, shapes, identities = load_aam_images(root / "ds")
    aam = build_aam(images, shapes, identities, AAMConfig(levels=2, reference_size=60.0, shape_components=8,
                                                          appearance_components=8, cootes=False, fitter="icia"))
    save_aam(aam, tmp_path / "a.npz")
    made = []

    class Recorded(aam_path.AAMTracker):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(aam_path, "AAMTracker", Recorded)
    learned, learn = [], AdaptiveUpdate.learn
    monkeypatch.setattr(AdaptiveUpdate, "learn", lambda self, *args: learned.append(1) or learn(self, *args))
    command = ["track", str(root / "video" / "frames"), "--method", "aam", "--aam", str(tmp_path / "a.npz"),
               "--fitter", str(root / "fitter.npz"), "--no-overlay"]
    assert main(command + ["--out", str(tmp_path / "plain")]) == 0
    assert main(command + ["--out", str(tmp_path / "adapted"), "--adapt"]) == 0
    plain, adapted = made
    trained = make_fitter("icia", aam)._prepared
    assert plain.adaptive is None
    for l, prepared in plain.aam_fitter._prepared.items():  # without --adapt the trained update matrices
        np.testing.assert_array_equal(prepared["sd_t"], trained[l]["sd_t"])
    assert len(learned) >= 30 and adapted.adaptive.n_frames >= 1  # learned on the frames it fitted
    said = json.loads((tmp_path / "adapted" / "track.json").read_text())["adaptation"]
    assert said == {"frames": adapted.adaptive.n_frames, "samples": 20 * adapted.adaptive.n_frames,
                    "features": {"0": aam.levels[0].shape.n_parameters, "1": aam.levels[1].shape.n_parameters}}
    assert json.loads((tmp_path / "plain" / "track.json").read_text())["adaptation"] is None
    for l, prepared in adapted.aam_fitter._prepared.items():
        np.testing.assert_array_equal(prepared["sd_t"], adapted.adaptive.gradient_matrix(l).T)
        assert not np.allclose(prepared["sd_t"], trained[l]["sd_t"])
    rows = [(tmp_path / d / "track.csv").read_text().splitlines() for d in ("plain", "adapted")]
    assert len(rows[0]) == len(rows[1]) == 71 and rows[0] != rows[1]
