"""Rigid-body and pinhole-camera helpers shared by the model, the data layer and the metrics.

Conventions used everywhere in a2si:
- A transform ``T_a_from_b`` is a 4x4 float64 matrix taking coordinates in frame ``b`` to
  frame ``a``: ``x_a = R @ x_b + t``.
- Cameras follow OpenCV: x right, y down, z forward; pixel ``(u, v)`` = (column, row).
- ``K`` is the 3x3 pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD projection onto SO(3)); dataset poses drift off it."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 float64 rigid transform from a 3x3 rotation and a translation (any 3-element shape)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (R^T, -R^T t): exact for rotations, no general inverse."""
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,3) points through a 4x4 transform; keeps the input's float dtype."""
    points = np.asarray(points)
    dtype = points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64
    out = points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return out.astype(dtype, copy=False)


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(4, 4) T_frame_from_cam of an OpenCV camera (x right, y down, z forward) at
    ``position`` looking at ``target``, upright: its image's up along ``up`` (all in the
    frame's coordinates)."""
    position = np.asarray(position, np.float64)
    z = np.asarray(target, np.float64) - position
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    x /= np.linalg.norm(x)
    return make_transform(np.stack([x, np.cross(z, x), z], axis=1), position)


def project(K: np.ndarray, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection. Returns (N,2) pixels (u, v) and (N,) depth z; z<=0 gives inf pixels."""
    points_cam = np.asarray(points_cam, dtype=np.float64)
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (points_cam @ np.asarray(K, dtype=np.float64).T)[:, :2] / z[:, None]
    uv[z <= 0] = np.inf
    return uv, z


def backproject_depth(depth: np.ndarray, K: np.ndarray, stride: int = 1
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Valid depth pixels (metres, 0 = invalid) to camera-frame points.

    Returns (N,3) float64 points and (N,2) int pixel coordinates (u, v) they came from.
    """
    depth = np.asarray(depth)
    vs, us = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]:stride]
    z = depth[vs, us].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    us, vs, z = us[ok], vs[ok], z[ok]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pts = np.stack([(us - cx) * z / fx, (vs - cy) * z / fy, z], axis=1)
    return pts, np.stack([us, vs], axis=1)


def lift_pixels(pixels: np.ndarray, depth: np.ndarray, K: np.ndarray,
                T_frame_from_cam: np.ndarray) -> np.ndarray:
    """(N,2) pixels (u, v) of camera ``K`` at (N,) z-depths -> (N,3) float64 points in the
    frame ``T_frame_from_cam`` takes that camera's coordinates into."""
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    rays = np.c_[pixels, np.ones(len(pixels))] @ np.linalg.inv(K).T
    T = np.asarray(T_frame_from_cam, dtype=np.float64)
    return (rays * np.asarray(depth, dtype=np.float64)[:, None]) @ T[:3, :3].T + T[:3, 3]


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations, in degrees."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error(t_a: np.ndarray, t_b: np.ndarray) -> float:
    """Euclidean distance between two translations (metres, when they are)."""
    return float(np.linalg.norm(np.asarray(t_a) - np.asarray(t_b)))


def is_rigid(T: np.ndarray, atol: float = 1e-5) -> bool:
    """True for a finite 4x4 matrix whose top-left block is a proper rotation."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (np.allclose(R.T @ R, np.eye(3), atol=atol) and abs(np.linalg.det(R) - 1) < atol
            and np.allclose(T[3], [0, 0, 0, 1]))


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    x, y, z, w = Rotation.from_matrix(orthonormalize(R)).as_quat()
    q = np.array([w, x, y, z], dtype=np.float64)
    return -q if q[0] < 0 else q
