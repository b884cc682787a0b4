"""Pinhole camera with OpenCV distortion, mounted on the body: the paper's image-formation model.

The paper (seed, eqs. 1-3) puts the camera at the origin with its optical axis down and maps a
ground point ``u`` to camera coordinates ``u' = M u`` (eq. 2) with ``M`` the rotation of pitch,
roll and yaw, then ``x1 = f u1'/u3'``, ``x2 = f u2'/u3'`` (eqs. 1 and 3). Here ``M`` is written
out explicitly as ``C_cn = (C_nb C_bc)^T``: NED to body from the INS attitude (Groves 2.24, via
:func:`companion.nav.rotations.euler_to_dcm`) and body to camera from the mounting rotation.

Camera axes follow OpenCV: x to the image right, y to the image bottom, z along the optical
axis. The default mounting looks straight down with the image top toward body forward.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from companion.nav.rotations import euler_to_dcm

# Camera axes expressed in body FRD (columns): x_c = body right, y_c = body aft, z_c = body down.
C_BC_DOWN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics ``K``, OpenCV distortion ``dist`` and the camera-to-body rotation ``c_bc``."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    c_bc: np.ndarray = field(default_factory=lambda: C_BC_DOWN.copy())

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0 and math.isfinite(self.cx) and math.isfinite(self.cy)):
            raise ValueError("camera intrinsics must be finite with fx, fy > 0")
        dist = np.asarray(self.dist, dtype=float).ravel()
        if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise ValueError(f"distortion must have 4, 5, 8, 12 or 14 finite terms, got {dist}")
        c_bc = np.asarray(self.c_bc, dtype=float)
        if c_bc.shape != (3, 3) or not np.allclose(c_bc @ c_bc.T, np.eye(3), atol=1e-6):
            raise ValueError("camera-to-body mounting must be a 3x3 rotation matrix")
        if np.linalg.det(c_bc) < 0:
            raise ValueError("camera-to-body mounting must be a proper rotation (det = +1)")
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "c_bc", c_bc)

    @property
    def k(self) -> np.ndarray:
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def scaled(self, factor: float) -> CameraModel:
        """The same camera for an image resized by ``factor`` (pixel-centre convention)."""
        return CameraModel(
            width=max(1, round(self.width * factor)),
            height=max(1, round(self.height * factor)),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            dist=self.dist,
            c_bc=self.c_bc,
        )

    # --- geometry -------------------------------------------------------------------------

    def c_nc(self, roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
        """Camera-to-NED rotation ``C_nb C_bc``; its transpose is the paper's ``M`` (eq. 2)."""
        return euler_to_dcm(roll_rad, pitch_rad, yaw_rad) @ self.c_bc

    def homography_ground_to_image(
        self, roll_rad: float, pitch_rad: float, yaw_rad: float, height_agl_m: float
    ) -> np.ndarray:
        """3x3 H taking flat-ground (north_m, east_m, 1) relative to the nadir to ideal pixels.

        A ground point at NED ``(n, e, h)`` from the camera has camera coordinates ``M (n, e, h)``
        (paper eq. 2); the pinhole projection of eqs. 1 and 3 with ``K`` then gives
        ``p ~ K M diag(1, 1, h) (n, e, 1)``, a plane-to-image homography (Hartley-Zisserman 8.1).
        """
        m = self.c_nc(roll_rad, pitch_rad, yaw_rad).T
        return self.k @ m @ np.diag([1.0, 1.0, height_agl_m])

    def project_ned(
        self, points_ned_m: np.ndarray, roll_rad: float, pitch_rad: float, yaw_rad: float
    ) -> np.ndarray:
        """Pixels (N x 2, distorted) of NED points relative to the camera; paper eqs. 2-3.

        Points behind the camera give NaN.
        """
        pts = np.atleast_2d(np.asarray(points_ned_m, dtype=float))
        cam = pts @ self.c_nc(roll_rad, pitch_rad, yaw_rad)  # rows: (M u)^T, eq. 2
        out = np.full((pts.shape[0], 2), np.nan)
        front = cam[:, 2] > 1e-9
        if np.any(front):
            xn = cam[front, :2] / cam[front, 2:3]  # eqs. 1 / 3 with f = 1
            out[front] = self.distort_normalized(xn)
        return out

    def distort_normalized(self, xn: np.ndarray) -> np.ndarray:
        """Pixels of normalised image coordinates (N x 2) through the OpenCV distortion model."""
        obj = np.column_stack([xn, np.ones(len(xn))]).reshape(-1, 1, 3)
        px, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), self.k, self.dist)
        return px.reshape(-1, 2)

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Ideal (distortion-free) pixels of measured pixels (N x 2)."""
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if not self.has_distortion:
            return pts.reshape(-1, 2).copy()
        return cv2.undistortPoints(pts, self.k, self.dist, P=self.k).reshape(-1, 2)

    def pixel_to_ground_ne(
        self,
        pixels: np.ndarray,
        roll_rad: float,
        pitch_rad: float,
        yaw_rad: float,
        height_agl_m: float,
    ) -> np.ndarray:
        """Flat-ground (north_m, east_m) offsets from the nadir of pixel rays (inverse of eq. 3).

        Rays at or above the horizon give NaN.
        """
        ideal = self.undistort_pixels(pixels)
        x_n = (ideal[:, 0] - self.cx) / self.fx
        y_n = (ideal[:, 1] - self.cy) / self.fy
        rays_c = np.column_stack([x_n, y_n, np.ones(len(ideal))])
        rays_n = rays_c @ self.c_nc(roll_rad, pitch_rad, yaw_rad).T
        out = np.full((len(ideal), 2), np.nan)
        down = rays_n[:, 2] > 1e-6
        out[down] = rays_n[down, :2] * (height_agl_m / rays_n[down, 2:3])
        return out

    def footprint_ne(
        self, roll_rad: float, pitch_rad: float, yaw_rad: float, height_agl_m: float
    ) -> np.ndarray:
        """Ground footprint corners (4 x 2 north/east m from the nadir): TL, TR, BR, BL."""
        corners = np.array(
            [[0.0, 0.0], [self.width, 0.0], [self.width, self.height], [0.0, self.height]]
        ) - 0.5
        return self.pixel_to_ground_ne(corners, roll_rad, pitch_rad, yaw_rad, height_agl_m)

    def tilt_rad(self, roll_rad: float, pitch_rad: float, yaw_rad: float) -> float:
        """Angle between the optical axis and the local vertical."""
        axis_down = self.c_nc(roll_rad, pitch_rad, yaw_rad)[2, 2]
        return math.acos(max(-1.0, min(1.0, axis_down)))

    @functools.cached_property
    def ideal_pixel_grid(self) -> np.ndarray:
        """Ideal pixel of every image pixel centre (H x W x 2, float32), for rendering."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height))
        ideal = self.undistort_pixels(np.column_stack([u.ravel(), v.ravel()]))
        return ideal.reshape(self.height, self.width, 2).astype(np.float32)


def load_calibration(path: str | Path, c_bc: np.ndarray | None = None) -> CameraModel:
    """Read an OpenCV calibration file (YAML/XML written by ``cv2.FileStorage``).

    Expects ``camera_matrix``, ``distortion_coefficients``, ``image_width`` and
    ``image_height`` as OpenCV's calibration sample writes them; an optional 3x3
    ``camera_to_body`` node (companion's extension) overrides the default down-looking mount.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera calibration not found: {path}")
    try:  # OpenCV's parser raises (as SystemError from the bindings) on malformed text
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        text = str(exc.__cause__ or exc).strip()
        where = re.search(r"in function '(.*)'", text)  # "file(line): what", OpenCV's own words
        raise ValueError(f"cannot parse camera calibration {path}: "
                         f"{where[1] if where else text.splitlines()[-1]}") from None
    if not fs.isOpened():
        raise ValueError(f"cannot parse camera calibration {path}")
    try:
        k = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        width = int(fs.getNode("image_width").real())
        height = int(fs.getNode("image_height").real())
        mount_node = fs.getNode("camera_to_body")
        mount = None if mount_node.empty() else mount_node.mat()
    finally:
        fs.release()
    if k is None or k.shape != (3, 3):
        raise ValueError(f"{path}: camera_matrix missing or not 3x3")
    if not (width > 0 and height > 0 and np.isfinite(k).all() and k[0, 0] > 0 and k[1, 1] > 0):
        raise ValueError(f"{path}: image_width, image_height and the focal lengths must be > 0")
    if dist is None:
        dist = np.zeros(5)
    if c_bc is None:
        c_bc = C_BC_DOWN if mount is None else mount
    return CameraModel(
        width=width,
        height=height,
        fx=float(k[0, 0]),
        fy=float(k[1, 1]),
        cx=float(k[0, 2]),
        cy=float(k[1, 2]),
        dist=np.asarray(dist, dtype=float).ravel(),
        c_bc=np.asarray(c_bc, dtype=float),
    )


def save_calibration(camera: CameraModel, path: str | Path) -> None:
    """Write ``camera`` in OpenCV's calibration format (readable by :func:`load_calibration`)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", int(camera.width))
        fs.write("image_height", int(camera.height))
        fs.write("camera_matrix", camera.k)
        fs.write("distortion_coefficients", camera.dist.reshape(1, -1))
        fs.write("camera_to_body", camera.c_bc)
    finally:
        fs.release()


class Undistorter:
    """Removes lens distortion with maps computed once per camera (``cv2.remap`` per frame).

    The output keeps ``K`` (``camera.ideal``), so geometry downstream is the pure pinhole of
    paper eq. 3; ``valid`` marks output pixels that came from inside the sensor.
    """

    def __init__(self, camera: CameraModel) -> None:
        self.camera = camera
        self.ideal = CameraModel(camera.width, camera.height, camera.fx, camera.fy,
                                 camera.cx, camera.cy, np.zeros(5), camera.c_bc)
        size = (camera.width, camera.height)
        self._maps = None
        self.valid = np.full((camera.height, camera.width), 255, np.uint8)
        if camera.has_distortion:
            self._maps = cv2.initUndistortRectifyMap(
                camera.k, camera.dist, None, camera.k, size, cv2.CV_16SC2
            )
            ones = np.full((camera.height, camera.width), 255, np.uint8)
            self.valid = self(ones)
            self.valid[self.valid < 255] = 0

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self._maps is None:
            return image
        return cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderValue=0)
