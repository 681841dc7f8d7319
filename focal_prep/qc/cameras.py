"""Pinhole camera math, pure NumPy: MuJoCo cameras and ROS ``CameraInfo`` as one convention.

Convention of everything focal-prep stores (``CONVENTION``): OpenCV's camera frame (x right,
y down, z forward), pixel centres at integer coordinates of the *dataset's* image (so that
``u = fx * x / z + cx`` indexes the stored frame), ``world_from_camera`` a 4x4 rigid transform
(camera frame -> world or the robot's base frame), ``K`` 3x3.

A MuJoCo camera looks along its -z with y up; its ``fovy`` is the vertical field of view of
the rendered image, pixels are square and the principal point is the image centre. MuJoCo
renders bottom-up (OpenGL); a dataset stores the render brought to its orientation
(``masks.sim.ORIENTATIONS``): ``flipud`` (the usual top-down image) keeps the plain K, ``none``
(a bottom-up image) and ``rot180`` appear as a negative fy or fx (a reflection is no rotation).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

CONVENTION = ("opencv: camera x right, y down, z forward; pixel centres at integer coordinates of the dataset's image; "
              "world_from_camera maps camera coordinates to world (or base-frame) coordinates, metres")
# MuJoCo camera axes (x right, y up, z backward) -> OpenCV (x right, y down, z forward)
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def mujoco_intrinsics(fovy_deg: float, width: int, height: int, orientation: str = "flipud") -> np.ndarray:
    """K of a MuJoCo ``fovy`` camera rendered at width x height, in the dataset's orientation."""
    fy = (height / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
    fx, cx, cy = fy, (width - 1) / 2.0, (height - 1) / 2.0
    if orientation == "none":  # the dataset keeps the bottom-up render: v -> H - 1 - v
        fy, cy = -fy, (height - 1) - cy
    elif orientation == "rot180":  # bottom-up render turned by 180 degrees = top-down mirrored: u -> W - 1 - u
        fx, cx = -fx, (width - 1) - cx
    elif orientation != "flipud":
        raise ValueError(f"unknown orientation {orientation!r} (none, flipud, rot180)")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def mujoco_world_from_camera(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """4x4 world_from_camera (OpenCV axes) from MuJoCo's ``data.cam_xpos`` [3] / ``cam_xmat`` [9]."""
    out = np.eye(4)
    out[:3, :3] = np.asarray(cam_xmat, np.float64).reshape(3, 3) @ MUJOCO_TO_OPENCV
    out[:3, 3] = cam_xpos
    return out


def rigid(translation: Any, rotation_xyzw: Any) -> np.ndarray:
    """4x4 transform from a translation and a unit quaternion (x, y, z, w; ROS order)."""
    x, y, z, w = (float(v) for v in rotation_xyzw)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 0:
        raise ValueError("rotation quaternion has zero length")
    x, y, z, w = x / n, y / n, z / n, w / n
    out = np.eye(4)
    out[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    out[:3, 3] = [float(v) for v in translation]
    return out


def camera_info_intrinsics(info: dict[str, Any]) -> dict[str, Any]:
    """One view's intrinsics from a ``CameraInfo`` / ``CameraCalibration`` record as ``convert
    mcap`` stores it (meta/camera_info.json: width, height, K row-major, D, distortion_model)."""
    k = [float(v) for v in info.get("K") or []]
    if len(k) != 9:
        raise ValueError(f"K has {len(k)} values, a CameraInfo has 9 (row-major 3x3)")
    K = np.array(k).reshape(3, 3)
    if not (K[0, 0] != 0 and K[1, 1] != 0 and K[2, 2] == 1):
        raise ValueError(f"K {k} is not a pinhole matrix (fx, fy non-zero, K[2][2] = 1): an uncalibrated camera publishes zeros")
    return {"width": int(info["width"]), "height": int(info["height"]), "K": K.tolist(),
            "distortion_model": str(info.get("distortion_model") or "none"), "D": [float(v) for v in info.get("D") or []]}


def project(K: np.ndarray, world_from_camera: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [N, 2] of world points [N, 3] and whether each is in front of the
    camera (z > 0); ``world_from_camera`` [4, 4] or one per point [N, 4, 4]."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    T = np.asarray(world_from_camera, np.float64)
    R, t = (T[..., :3, :3], T[..., :3, 3])
    cam = np.einsum("...ji,...j->...i", R, p - t)  # R^T (p - t)
    z = cam[..., 2]
    front = z > 1e-9
    zs = np.where(front, z, np.nan)
    uv = np.stack([K[0, 0] * cam[..., 0] / zs + K[0, 1] * cam[..., 1] / zs + K[0, 2], K[1, 1] * cam[..., 1] / zs + K[1, 2]], axis=-1)
    return uv, front


def is_rigid(T: np.ndarray, atol: float = 1e-4) -> bool:
    """A finite 4x4 rigid transform (orthonormal rotation with det +1, last row 0 0 0 1)."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=atol) and abs(np.linalg.det(R) - 1) < atol and np.allclose(T[3], [0, 0, 0, 1], atol=atol))
