"""Perspective head pose from fitted 3D landmarks by ``cv2.solvePnP`` (POSIT's modern form)."""

from __future__ import annotations

import numpy as np

from d3dmm.core.rotation import matrix_to_rotvec, rotvec_to_euler


def camera_matrix(width, height, focal_px=None):
    """(3, 3) pinhole intrinsics: the principal point at the image centre, focal ``focal_px`` (default the width)."""
    f = float(width if focal_px is None else focal_px)
    if not f > 0:
        raise ValueError(f"--focal-px: expected a positive focal length in pixels, got {focal_px}")
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def perspective_pose(points3d, points2d, camera, start=None):
    """The camera-frame pose of a 3D shape seen at 2D points.

    Parameters
    ----------
    points3d : (L, 3) float, mm, model frame
    points2d : (L, 2) float, px
    camera : (3, 3) float
    start : WeakPerspectivePose, optional
        The weak-perspective pose, to start the iterations from (its rotation; depth from its scale).

    Returns
    -------
    dict
        ``yaw_deg``, ``pitch_deg``, ``roll_deg`` (the model's convention, as ``WeakPerspectivePose.euler``)
        and ``t_mm`` (3,), the model origin in the camera frame.
    """
    import cv2

    obj = np.ascontiguousarray(points3d, dtype=np.float64)
    img = np.ascontiguousarray(points2d, dtype=np.float64)
    if start is not None:
        f = camera[0, 0]
        z = f / start.scale
        t0 = np.array([(start.tx - camera[0, 2]) * z / f, (start.ty - camera[1, 2]) * z / f, z])
        ok, rvec, tvec = cv2.solvePnP(obj, img, camera, None, start.rotvec.reshape(3, 1).copy(), t0.reshape(3, 1),
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    else:
        ok, rvec, tvec = cv2.solvePnP(obj, img, camera, None, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        raise ValueError("solvePnP found no pose")
    # The model's y points down the image as the camera's does, so the rotation is the pose's.
    R, _ = cv2.Rodrigues(rvec)
    yaw, pitch, roll = rotvec_to_euler(matrix_to_rotvec(R))
    return {"yaw_deg": float(yaw), "pitch_deg": float(pitch), "roll_deg": float(roll), "t_mm": tvec.reshape(-1).tolist()}
