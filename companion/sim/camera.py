"""Synthetic downward camera: the view a calibrated camera at a given pose sees over a map.

This is the inverse of the matcher's geometry (paper eqs. 1-3): each output pixel is undistorted,
its ray is intersected with flat ground, and the ground point is looked up in a *source* map
with one ``cv2.remap`` (the per-pixel form of a ``warpPerspective`` of the map window, needed
because of lens distortion). Rendering from another year's orthophoto than the matcher's map
and adding seeded photometric change, vignetting, shadows, blur and noise gives frames that
differ from the map as a real flight on another day would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.vision.camera import CameraModel
from companion.vision.mapstore import MapStore


@dataclass(frozen=True)
class Photometric:
    """Ranges of seeded image degradations (uniform draws per frame)."""

    gain: tuple[float, float] = (0.75, 1.25)
    bias_dn: tuple[float, float] = (-20.0, 20.0)
    gamma: tuple[float, float] = (0.8, 1.25)
    channel_jitter: float = 0.08  # per-channel gain spread (white balance)
    vignetting: tuple[float, float] = (0.0, 0.35)  # relative fall-off at the corners
    shadows: tuple[int, int] = (0, 3)  # number of soft cloud shadows
    shadow_depth: tuple[float, float] = (0.2, 0.5)
    blur_sigma_px: tuple[float, float] = (0.0, 1.5)
    noise_sigma_dn: tuple[float, float] = (1.0, 5.0)

    def apply(self, bgr: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Degrade a BGR uint8 image; deterministic for a seeded ``rng``."""
        h, w = bgr.shape[:2]
        img = bgr.astype(np.float32) / 255.0
        img = img ** rng.uniform(*self.gamma)
        gains = rng.uniform(*self.gain) * (1.0 + rng.uniform(-1, 1, 3) * self.channel_jitter)
        img = img * gains.astype(np.float32) + rng.uniform(*self.bias_dn) / 255.0
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        shade = 1.0 - rng.uniform(*self.vignetting) * r2
        for _ in range(int(rng.integers(self.shadows[0], self.shadows[1] + 1))):
            cx, cy = rng.uniform(0, w), rng.uniform(0, h)
            rad = rng.uniform(0.1, 0.4) * max(w, h)
            blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * rad**2))
            shade *= 1.0 - rng.uniform(*self.shadow_depth) * blob
        img *= shade[..., None]
        sigma = rng.uniform(*self.blur_sigma_px)
        if sigma > 0.05:
            img = cv2.GaussianBlur(img, (0, 0), sigma)
        noise = rng.standard_normal(img.shape, dtype=np.float32)
        img += noise * np.float32(rng.uniform(*self.noise_sigma_dn) / 255.0)
        return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def render_view(
    source: MapStore,
    camera: CameraModel,
    lat_deg: float,
    lon_deg: float,
    height_agl_m: float,
    roll_rad: float,
    pitch_rad: float,
    yaw_rad: float,
    photometric: Photometric | None = None,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """BGR uint8 frame (camera size) seen from the camera at the pose; black off the map."""
    if not height_agl_m > 0:
        raise ValueError("height above ground must be > 0")
    h_g2i = camera.homography_ground_to_image(roll_rad, pitch_rad, yaw_rad, height_agl_m)
    col0, row0 = source.latlon_to_pixel(lat_deg, lon_deg)
    jac = source.jacobian_px_per_ne(lat_deg, lon_deg)
    # ideal pixel -> ground (n, e) -> source level-0 pixel, as one homography.
    ground_to_src = np.array([[jac[0, 0], jac[0, 1], col0], [jac[1, 0], jac[1, 1], row0],
                              [0.0, 0.0, 1.0]])
    h_src = ground_to_src @ np.linalg.inv(h_g2i)
    ideal = camera.ideal_pixel_grid
    src_px = cv2.perspectiveTransform(ideal.reshape(-1, 1, 2), h_src).reshape(ideal.shape)
    # Rays at or above the horizon meet the ground plane "behind" the camera: blank them.
    down_row = camera.c_nc(roll_rad, pitch_rad, yaw_rad)[2] @ np.linalg.inv(camera.k)
    down = (ideal[..., 0] * down_row[0] + ideal[..., 1] * down_row[1] + down_row[2]) > 1e-6
    cam_gsd = height_agl_m / math.sqrt(camera.fx * camera.fy)
    dec = 1
    while dec * 2 * source.gsd_m(lat_deg, lon_deg) <= cam_gsd:
        dec *= 2
    out = np.zeros((camera.height, camera.width, 3), np.uint8)
    if down.any():
        pts = src_px[down]
        lo = np.maximum(np.floor(pts.min(axis=0)).astype(int) - 2 * dec, -2 * dec)
        hi = np.minimum(np.ceil(pts.max(axis=0)).astype(int) + 2 * dec,
                        [source.width + 2 * dec, source.height + 2 * dec])
        if np.all(hi > lo):
            win = source.read(int(lo[0]), int(lo[1]), int(hi[0] - lo[0]), int(hi[1] - lo[1]),
                              dec, rgb=True)
            map_x, map_y = win.from_level0(src_px[..., 0], src_px[..., 1])
            map_x = np.where(down, map_x, -10.0).astype(np.float32)
            map_y = np.where(down, map_y, -10.0).astype(np.float32)
            rgb = np.where(win.valid[..., None], win.image, 0).astype(np.uint8)
            out = cv2.remap(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), map_x, map_y,
                            cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    if photometric is not None:
        out = photometric.apply(out, rng if rng is not None else np.random.default_rng(0))
    return out
