"""Exact synthetic views for the alignment tests: cameras on the x axis and pinhole projection."""

from __future__ import annotations

import numpy as np


def cam_on_x(x: float, yaw_deg: float) -> np.ndarray:
    """T_world_cam of an OpenCV camera at (x, 0, 0) looking along +z turned by yaw about y."""
    a = np.deg2rad(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T[:3, 3] = [x, 0.0, 0.0]
    return T


def project(T_world_cam: np.ndarray, X: np.ndarray, intr):
    """World points [N, 3] -> pixels [N, 2], in-view mask [N] (in front by > 0.1 m, inside the
    image) and camera z-depth [N]."""
    Xc = (X - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    uv = np.c_[Xc[:, 0] / Xc[:, 2] * intr.fx + intr.cx, Xc[:, 1] / Xc[:, 2] * intr.fy + intr.cy]
    ok = (Xc[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
    return uv, ok, Xc[:, 2]
