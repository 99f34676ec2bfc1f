"""rgb_array frames of the arena, the car, its LiDAR returns and its recent path (numpy only)."""
from __future__ import annotations

import math

import numpy as np

import mppi

SIZE = 400


def draw_frame(arena, pose, scan, path, collision: bool) -> np.ndarray:
    """(SIZE, SIZE, 3) uint8. ``arena`` = (wall radius, inner radius) or None (real car: the
    view is centred on the car); ``pose`` = (x, y, yaw) of the centre of gravity or None."""
    img = np.full((SIZE, SIZE, 3), 255, dtype=np.uint8)
    half = (arena[0] if arena else 3.0) * 1.05
    scale = SIZE / (2 * half)
    x0, y0, yaw = pose if pose is not None else (0.0, 0.0, 0.0)
    cx, cy = (0.0, 0.0) if arena else (x0, y0)
    u = (np.arange(SIZE) + 0.5) / scale - half + cx  # world x of each column
    w = half - (np.arange(SIZE) + 0.5) / scale + cy  # world y of each row (up is +y)
    X, Y = np.meshgrid(u, w)
    if arena:
        rad = np.hypot(X, Y)
        for r in arena:
            if r > 0:
                img[np.abs(rad - r) < 2.0 / scale] = (60, 60, 60)

    def dots(px, py, colour, size=1):
        i = np.floor((half + cy - py) * scale).astype(int)
        j = np.floor((px - cx + half) * scale).astype(int)
        for di in range(-size + 1, size):
            for dj in range(-size + 1, size):
                ii, jj = i + di, j + dj
                ok = (ii >= 0) & (ii < SIZE) & (jj >= 0) & (jj < SIZE)
                img[ii[ok], jj[ok]] = colour

    if path:
        p = np.asarray(path)
        dots(p[:, 0], p[:, 1], (80, 120, 230))
    # the car: a rectangle centred on the CG
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly = c * (X - x0) + s * (Y - y0), -s * (X - x0) + c * (Y - y0)
    body = (np.abs(lx) <= 0.29) & (np.abs(ly) <= 0.155)
    img[body] = (220, 40, 40) if collision else (240, 150, 30)
    if scan is not None:
        pts = mppi.scan_points(scan)
        lidar = (x0 + 0.10 * c, y0 + 0.10 * s)
        px = lidar[0] + c * pts[:, 0] - s * pts[:, 1]
        py = lidar[1] + s * pts[:, 0] + c * pts[:, 1]
        dots(px, py, (30, 170, 60), size=2)
    return img
