"""Orthorectify a frame onto the map's pixel grid around the camera's nadir (flat ground).

A template pixel ``t = (j, i)`` is a ground point ``ne = A (t - t_nadir)`` with
``A = d(north, east)/d(template px)``; the paper's eqs. 2-3 (via
:meth:`CameraModel.homography_ground_to_image`) take it into the image, so the whole warp is one
homography ``H_img<-tpl = H_img<-ground [A | -A t_nadir; 0 0 1]`` plus the lens distortion.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from companion.vision.camera import CameraModel


@dataclass(frozen=True)
class TemplateGrid:
    """Template size and where the camera nadir falls in it (template pixel coordinates)."""

    width: int
    height: int
    nadir_j: float
    nadir_i: float
    a_ne_per_px: np.ndarray  # 2x2 d(north_m, east_m)/d(j, i)


def template_grid(
    camera: CameraModel,
    roll_rad: float,
    pitch_rad: float,
    poses: list[tuple[float, float]],
    a_ne_per_px: np.ndarray,
) -> TemplateGrid:
    """Smallest grid holding the footprint for every (yaw_rad, height_agl_m) in ``poses``."""
    edge = np.linspace(0.0, 1.0, 9)[:-1]
    w, h = camera.width - 0.5, camera.height - 0.5
    border = np.vstack([
        np.column_stack([-0.5 + edge * (w + 0.5), np.full_like(edge, -0.5)]),
        np.column_stack([np.full_like(edge, w), -0.5 + edge * (h + 0.5)]),
        np.column_stack([w - edge * (w + 0.5), np.full_like(edge, h)]),
        np.column_stack([np.full_like(edge, -0.5), h - edge * (h + 0.5)]),
    ])
    px_per_ne = np.linalg.inv(a_ne_per_px)
    pts = []
    for yaw, height_agl_m in poses:
        ne = camera.pixel_to_ground_ne(border, roll_rad, pitch_rad, yaw, height_agl_m)
        if not np.all(np.isfinite(ne)):
            raise ValueError("the frame sees the horizon: no flat-ground footprint")
        pts.append(ne @ px_per_ne.T)
    uv = np.vstack(pts)
    lo, hi = np.floor(uv.min(axis=0)), np.ceil(uv.max(axis=0))
    return TemplateGrid(int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1, -lo[0], -lo[1],
                        np.asarray(a_ne_per_px, float))


def orthorectify(
    image: np.ndarray,
    valid_in: np.ndarray,
    camera: CameraModel,
    roll_rad: float,
    pitch_rad: float,
    yaw_rad: float,
    height_agl_m: float,
    grid: TemplateGrid,
) -> tuple[np.ndarray, np.ndarray]:
    """An undistorted frame resampled onto ``grid`` and its validity mask.

    ``camera`` must be distortion-free (undistort first, :class:`Undistorter`); ``valid_in``
    (uint8, 255 = valid) marks the frame's usable pixels.
    """
    a = grid.a_ne_per_px
    t_to_ground = np.array([
        [a[0, 0], a[0, 1], -(a[0, 0] * grid.nadir_j + a[0, 1] * grid.nadir_i)],
        [a[1, 0], a[1, 1], -(a[1, 0] * grid.nadir_j + a[1, 1] * grid.nadir_i)],
        [0.0, 0.0, 1.0],
    ])
    h_img_tpl = camera.homography_ground_to_image(roll_rad, pitch_rad, yaw_rad, height_agl_m)
    h_img_tpl = h_img_tpl @ t_to_ground
    size = (grid.width, grid.height)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    out = cv2.warpPerspective(image, h_img_tpl, size, flags=flags, borderValue=0)
    valid = cv2.warpPerspective(valid_in, h_img_tpl, size, flags=flags, borderValue=0) == 255
    return out, valid
