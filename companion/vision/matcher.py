"""Scene matching: one camera frame + INS attitude + height + prior -> an absolute fix.

Pipeline (docs/vision.md has the reasoning and the measured figures):

1. validate the inputs; undistort; shrink the frame (area filter) near the matching resolution;
2. choose a coarse and a fine pyramid level of the map (powers of two over its overviews);
3. orthorectify the frame onto the map grid around its nadir for each heading hypothesis
   around the INS yaw (paper eqs. 1-3 as a homography, :mod:`companion.vision.ortho`);
4. correlate doubled-angle gradient orientations (:mod:`companion.vision.orientation`) over
   the map window that the prior's 3-sigma ellipse and the footprint span;
5. reject weak, ambiguous (second peak close to the first) or edge-of-search results; a rival
   too close to call at the coarse level, or a weak peak's strongest rival, is re-scored at the
   fine level (coarse-to-fine verification) instead of being rejected outright;
6. refine position and heading at the fine level; sub-pixel peak by a quadratic fit, heading by a
   parabola through the hypotheses' peaks; covariance from the score surface's curvature and
   noise.

The fix is the camera's position; ``north_m``/``east_m`` are the fix minus the prior position
(local NED, metres), ``heading_rad`` the vehicle (body) yaw the frame agrees with.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from companion.nav.rotations import euler_to_dcm, wrap_pi
from companion.types import Frame, VisionFix
from companion.vision.camera import CameraModel, Undistorter
from companion.vision.config import MatcherConfig
from companion.vision.mapstore import MapStore, MapWindow
from companion.vision.orientation import correlate, orientation_field
from companion.vision.ortho import TemplateGrid, orthorectify, template_grid

log = logging.getLogger(__name__)
_N_RIVALS = 4  # local maxima kept per score surface as rival candidates


class NoFix(Exception):
    """Internal: a rejection carrying its reason (``key: detail``)."""


@dataclass(frozen=True)
class _Peak:
    score: float
    j: float  # sub-pixel template offset in the search window
    i: float
    hess: np.ndarray  # 2x2 score Hessian at the peak (per px^2)
    rivals: tuple[tuple[float, float, float], ...]  # strongest other maxima (score, j, i)
    noise: float  # robust std of the score surface
    edges: int = 0  # template pixels with a strong edge: the support of the fit
    on_border: bool = False  # at the search area's edge or next to unscored positions


_Rival = tuple[float, float, float, float]  # (score, yaw offset, j, i) of a coarse rival place


@dataclass(frozen=True, slots=True)
class _Inputs:
    """The checked inputs of one match, so that later steps need not test them again."""

    gray: np.ndarray
    roll: float
    pitch: float
    yaw: float
    height_m: float
    lat0: float
    lon0: float
    sigma_m: float  # largest prior position sigma
    tilt: float  # camera axis off vertical, rad


@dataclass(frozen=True, slots=True)
class _View:
    """The frame as every search orthorectifies it: undistorted, shrunk, with its INS attitude."""

    image: np.ndarray
    valid: np.ndarray
    cam: CameraModel
    roll: float
    pitch: float
    yaw: float
    jac: np.ndarray  # level-0 map px per (n, e) m at the prior


@dataclass(frozen=True, slots=True)
class _Plan:
    """Where and at which map levels to search, fixed once per frame before any correlation."""

    view: _View
    col0: float  # the prior in level-0 map pixels
    row0: float
    gsd0: float  # level-0 metres per pixel
    dec_c: int  # coarse and fine decimation (powers of two)
    dec_f: int
    radius_px: float  # footprint radius in coarse pixels: sets the heading and scale steps
    search_m: float  # search half-width around the prior

    @property
    def refine_m(self) -> float:
        """Fine search half-width: the coarse peak is good to a few coarse pixels."""
        return 2.5 * self.dec_c * self.gsd0

    def fine_step(self, coarse_step: float) -> float:
        """Fine heading step: the coarse one scaled to the finer pixels (halved on one level)."""
        return coarse_step * self.dec_f / self.dec_c if self.dec_f < self.dec_c else coarse_step / 2


@dataclass(frozen=True, slots=True)
class _Scan:
    """One search's peak per hypothesis, with the map window and template grid they refer to."""

    peaks: list[_Peak]
    win: MapWindow
    grid: TemplateGrid

    @property
    def scores(self) -> list[float]:
        return [p.score for p in self.peaks]

    @property
    def best_k(self) -> int:
        return int(np.argmax(self.scores))

    @property
    def best(self) -> _Peak:
        return self.peaks[self.best_k]

    def to_level0(self, j: float, i: float) -> tuple[float, float]:
        """Level-0 map pixel of the nadir of a template placed at (j, i) in the window."""
        col, row = self.win.to_level0(j + self.grid.nadir_j, i + self.grid.nadir_i)
        return float(col), float(row)

    def vertex(self, samples: Sequence[float], step: float) -> float:
        """The sampled value (``step`` apart) at the best score, refined between the samples."""
        k = self.best_k
        return samples[k] + _parabola_offset(self.scores, k) * step


@dataclass(frozen=True, slots=True)
class _Coarse:
    """The coarse heading search's accepted peak and the rivals left to verify at the fine level."""

    scan: _Scan
    height_m: float  # height above ground the templates assume (after the height sweep)
    step: float  # heading step, rad
    d_yaw: float  # best yaw offset from the INS yaw, sub-step
    rivals: list[_Rival]  # strongest first
    close: list[_Rival]  # the leading rivals too close to call at the coarse level

    @property
    def best(self) -> _Peak:
        return self.scan.best


@dataclass(frozen=True, slots=True)
class _Fine:
    """Three heading hypotheses at the fine level around one coarse place."""

    scan: _Scan
    offsets: list[float]  # yaw offsets of the hypotheses
    step: float

    @property
    def peak(self) -> _Peak:
        return self.scan.best

    @property
    def d_yaw(self) -> float:
        return self.scan.vertex(self.offsets, self.step)


class SceneMatcher:
    """Matches frames of one camera against one map; keeps counts of rejection reasons."""

    def __init__(
        self, map_store: MapStore, camera: CameraModel, config: MatcherConfig | None = None
    ) -> None:
        self.map = map_store
        self.camera = camera
        self.config = config or MatcherConfig()
        self._undistort = Undistorter(camera)
        self.rejections: Counter[str] = Counter()

    def match(
        self,
        frame: Frame,
        attitude_rad: Sequence[float],
        height_agl_m: float,
        prior_lat_deg: float,
        prior_lon_deg: float,
        prior_cov_ne_m2: np.ndarray,
    ) -> VisionFix:
        """One fix (or ``ok=False`` with a reason) for ``frame``; never raises on bad data.

        ``attitude_rad`` is the INS (roll, pitch, yaw) of the body at the frame's capture,
        ``height_agl_m`` the camera height over flat ground, ``prior_cov_ne_m2`` the 2x2
        covariance (north, east; m^2) of the prior horizontal position.
        """
        t0 = time.perf_counter()
        t_s = float(getattr(frame, "t_s", math.nan))
        try:
            inputs = self._check_inputs(frame, attitude_rad, height_agl_m, prior_lat_deg,
                                        prior_lon_deg, prior_cov_ne_m2)
            fix = self._match(t_s, inputs)
        except NoFix as exc:
            fix = VisionFix(t_s=t_s, ok=False, reason=str(exc))
        except (ValueError, cv2.error) as exc:
            fix = VisionFix(t_s=t_s, ok=False, reason=f"bad input: {exc}")
        fix.ms = (time.perf_counter() - t0) * 1e3
        if not fix.ok:
            self.rejections[fix.reason.split(":")[0]] += 1
            log.debug("no fix at t=%.3f: %s", t_s, fix.reason)
        return fix

    # --- the pipeline ----------------------------------------------------------------------

    def _check_inputs(
        self,
        frame: Frame,
        attitude_rad: Sequence[float],
        height_agl_m: float,
        lat0: float,
        lon0: float,
        cov_prior: np.ndarray,
    ) -> _Inputs:
        """Reject bad data and too steep a view before any map is read."""
        gray = self._check_frame(frame)
        roll, pitch, yaw = _check_attitude(attitude_rad)
        if not (math.isfinite(height_agl_m) and height_agl_m > 0):
            raise NoFix(f"bad input: height above ground must be > 0, got {height_agl_m}")
        if not (math.isfinite(lat0) and math.isfinite(lon0) and abs(lat0) <= 90):
            raise NoFix("bad input: prior position is not finite")
        sigma_m = _check_prior_cov(cov_prior)
        tilt = self.camera.tilt_rad(roll, pitch, yaw)
        if tilt > math.radians(self.config.max_tilt_deg):
            raise NoFix(f"tilt: camera {math.degrees(tilt):.0f} deg off vertical")
        return _Inputs(gray, roll, pitch, yaw, height_agl_m, lat0, lon0, sigma_m, tilt)

    def _match(self, t_s: float, inputs: _Inputs) -> VisionFix:
        """The steps in order; each raises :class:`NoFix` at its first failed check."""
        plan = self._plan(inputs)
        coarse = self._search_heading(plan, self._sweep_height(plan, inputs.height_m))
        fine = self._fine_level(plan, coarse, coarse.d_yaw, coarse.best.j, coarse.best.i)
        log.debug("fine/coarse score %.4f / %.4f", fine.peak.score, coarse.best.score)
        ratio = self._verify_rivals(plan, coarse, fine)
        return self._fix(t_s, inputs, plan, coarse, fine, ratio)

    def _plan(self, inputs: _Inputs) -> _Plan:
        """Project the prior into the map, prepare the frame, choose the levels and search radius.

        The levels follow from the footprint's extent on the map so that the templates are about
        ``coarse_template_px`` / ``fine_template_px`` wide; the radius from the prior's sigma.
        """
        cfg = self.config
        col0, row0 = self.map.latlon_to_pixel(inputs.lat0, inputs.lon0)
        jac = self.map.jacobian_px_per_ne(inputs.lat0, inputs.lon0)  # level-0 px per (n, e) m
        if not (math.isfinite(col0) and math.isfinite(row0) and np.all(np.isfinite(jac))):
            raise NoFix("no map coverage: the prior cannot be projected into the map's CRS")
        gsd0 = 1.0 / math.sqrt(abs(np.linalg.det(jac)))
        frame_u8, frame_valid, cam = self._prepare_frame(inputs.gray, inputs.height_m, gsd0)
        fp = cam.footprint_ne(inputs.roll, inputs.pitch, inputs.yaw, inputs.height_m)
        if not np.all(np.isfinite(fp)):
            raise NoFix("tilt: the frame sees the horizon")
        extent_px = float(np.ptp(fp @ jac.T, axis=0).max())
        dec_c = _pow2_at_least(extent_px / cfg.coarse_template_px)
        dec_f = max(min(dec_c, _pow2_at_least(extent_px / cfg.fine_template_px)), 1)
        search_m = cfg.search_sigma * inputs.sigma_m
        if search_m / (gsd0 * dec_c) > cfg.max_search_px:
            raise NoFix(f"prior: {search_m:.0f} m search radius exceeds {cfg.max_search_px} "
                        "coarse pixels (prior too uncertain for one frame)")
        view = _View(frame_u8, frame_valid, cam, inputs.roll, inputs.pitch, inputs.yaw, jac)
        return _Plan(view, col0, row0, gsd0, dec_c, dec_f, _heading_radius_px(fp, jac, dec_c),
                     search_m)

    def _sweep_height(self, plan: _Plan, height_m: float) -> float:
        """Height above ground at the best image scale, searched at the INS yaw when configured.

        Height above take-off or a barometer is often not height above *this* ground.
        """
        cfg = self.config
        h_m = height_m
        if cfg.height_search_frac > 0:
            s_step = cfg.heading_step_px / plan.radius_px
            n_s = math.ceil(cfg.height_search_frac / s_step - 1e-9)
            scales = [1.0 + k * s_step for k in range(-n_s, n_s + 1) if 1.0 + k * s_step > 0.2]
            scan = self._coarse_scan(plan, [(0.0, height_m * s) for s in scales])
            if scan.best_k in (0, len(scales) - 1):
                raise NoFix("height: best image scale at the edge of the height search")
            h_m = height_m * scan.vertex(scales, s_step)
        log.debug("height search: %.1f m -> %.1f m", height_m, h_m)
        return h_m

    def _search_heading(self, plan: _Plan, h_m: float) -> _Coarse:
        """Coarse search over heading hypotheses; rejects weak, edge and unstable peaks."""
        cfg = self.config
        step = min(cfg.heading_step_px / plan.radius_px,
                   math.radians(max(cfg.heading_search_deg, 1e-3)))
        n_side = math.ceil(math.radians(cfg.heading_search_deg) / step - 1e-9)
        offsets = [k * step for k in range(-n_side, n_side + 1)]
        scan = self._coarse_scan(plan, [(d, h_m) for d in offsets])
        best_k, best = scan.best_k, scan.best
        if best.score < cfg.min_verified_peak:
            raise NoFix(f"weak match: peak {best.score:.3f} < {cfg.min_verified_peak}")
        if best.on_border:
            raise NoFix("edge: best match on the border of the searched area")
        if len(offsets) > 1 and best_k in (0, len(offsets) - 1):
            raise NoFix("heading: best match at the edge of the heading search")
        # A true match barely moves when the heading changes by one step; a chance peak jumps.
        for k in (best_k - 1, best_k + 1):
            if 0 <= k < len(scan.peaks) and _far(scan.peaks[k], best, cfg.stable_px):
                raise NoFix("unstable: the peak moves between heading hypotheses")
        rivals = _rivals(scan.peaks, best_k, offsets, cfg.exclusion_px)
        return _Coarse(scan, h_m, step, scan.vertex(offsets, step), rivals,
                       self._rivals_to_verify(best, rivals))

    def _rivals_to_verify(self, best: _Peak, rivals: list[_Rival]) -> list[_Rival]:
        """The coarse rivals too close to call; rejects a match with too many of them."""
        cfg = self.config
        close = [r for r in rivals if r[0] > cfg.max_peak_ratio * best.score]
        if best.score < cfg.min_peak:  # weak: accepted only if the best rival fails the fine test
            if not rivals:
                raise NoFix(f"weak match: peak {best.score:.3f} < {cfg.min_peak}, no rival to test")
            close = close or rivals[:1]
        if len(close) > cfg.max_verified_rivals:
            raise NoFix(f"ambiguous: {len(close)} rival peaks >= {cfg.max_peak_ratio} of the best")
        return close

    def _fine_level(self, plan: _Plan, coarse: _Coarse, d0: float, j: float, i: float) -> _Fine:
        """Fine refinement around a coarse place, three headings for the heading parabola."""
        step = plan.fine_step(coarse.step)
        offsets = [d0 - step, d0, d0 + step]
        col, row = coarse.scan.to_level0(j, i)
        scan = self._search(plan.view, [(d, coarse.height_m) for d in offsets], plan.dec_f, col,
                            row, plan.refine_m, check=False)
        return _Fine(scan, offsets, step)

    def _verify_rivals(self, plan: _Plan, coarse: _Coarse, fine: _Fine) -> float:
        """Rival / best score ratio of the fix; rejects it when a close rival holds at fine level.

        Coarse-to-fine verification: a coarse rival too close to call is re-scored at the fine
        level, where the finer edges of the true place still agree and a chance one does not.
        """
        cfg = self.config
        best, pf = coarse.best, fine.peak
        if not coarse.close:
            return coarse.rivals[0][0] / best.score if coarse.rivals else 0.0
        # A true match keeps most of its score at the finer scale; a chance alignment of
        # coarse blobs does not (measured: chance fine/coarse <= 0.64, true >= 0.67).
        if pf.score < cfg.min_fine_retention * best.score:
            raise NoFix(f"ambiguous: fine-level score {pf.score:.3f} keeps less than "
                        f"{cfg.min_fine_retention} of the coarse {best.score:.3f}")
        ratios = [r[0] / best.score for r in coarse.rivals[len(coarse.close):]]
        for _, d0, j, i in coarse.close:
            s_rival = max(self._fine_level(plan, coarse, d0, j, i).scan.scores)
            log.debug("fine verification: rival %.4f best %.4f coarse %.4f", s_rival, pf.score,
                      best.score)
            if s_rival > cfg.max_fine_peak_ratio * pf.score:
                raise NoFix(f"ambiguous: second peak {s_rival:.3f} vs best {pf.score:.3f} "
                            "at the fine level")
            ratios.append(s_rival / pf.score)
        return max(ratios)

    def _fix(
        self, t_s: float, inputs: _Inputs, plan: _Plan, coarse: _Coarse, fine: _Fine, ratio: float
    ) -> VisionFix:
        """The accepted fix: camera position, heading, covariance, quality and line of sight."""
        cfg = self.config
        pf, h_m = fine.peak, coarse.height_m
        col, row = fine.scan.to_level0(pf.j, pf.i)
        lat, lon = self.map.pixel_to_latlon(col, row)
        ne_per_px0 = np.linalg.inv(plan.view.jac)
        d_ne = ne_per_px0 @ np.array([col - plan.col0, row - plan.row0])
        cov = self._covariance(fine, plan.dec_f, ne_per_px0)
        # A tilt error d rotates every ray and moves the ground fix by h d / cos^2(tilt).
        att_m = h_m * math.radians(cfg.attitude_sigma_deg) / math.cos(inputs.tilt) ** 2
        cov[:2, :2] += (att_m**2 + cfg.map_sigma_m**2) * np.eye(2)
        quality = float(np.clip(coarse.best.score * (1.0 - ratio), 0.0, 1.0))
        yaw_fix = wrap_pi(inputs.yaw + fine.d_yaw)
        axis_body = self.camera.c_bc[:, 2]  # the optical axis, body FRD
        axis_ned = euler_to_dcm(inputs.roll, inputs.pitch, yaw_fix) @ axis_body
        return VisionFix(
            t_s=t_s, ok=True, lat_deg=lat, lon_deg=lon,
            north_m=float(d_ne[0]), east_m=float(d_ne[1]),
            heading_rad=yaw_fix, cov_neh=cov, quality=quality,
            inliers=pf.edges, reason="", los_ned_m=axis_ned * (h_m / axis_ned[2]),
            los_body=axis_body.copy(),
        )

    def _check_frame(self, frame: Frame) -> np.ndarray:
        img = getattr(frame, "image", None)
        if not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.size == 0:
            raise NoFix("bad image: not a 2-D gray or 3-channel array")
        if img.shape[0] != self.camera.height or img.shape[1] != self.camera.width:
            raise NoFix(f"bad image: {img.shape[1]}x{img.shape[0]} px but the calibration is "
                        f"{self.camera.width}x{self.camera.height}")
        if img.dtype != np.uint8:
            if not np.issubdtype(img.dtype, np.number) or not np.all(np.isfinite(img)):
                raise NoFix("bad image: non-finite or non-numeric pixels")
            img = cv2.normalize(img.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX)
            img = img.astype(np.uint8)
        if img.ndim == 3:
            if img.shape[2] == 1:
                img = img[..., 0]
            elif img.shape[2] in (3, 4):
                img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)  # BGR, as cv2.imread gives
            else:
                raise NoFix(f"bad image: {img.shape[2]} channels")
        if float(img.std()) < 2.0:
            raise NoFix("low texture: the frame is blank")
        return np.ascontiguousarray(img)

    def _prepare_frame(
        self, gray: np.ndarray, height_agl_m: float, gsd0: float
    ) -> tuple[np.ndarray, np.ndarray, CameraModel]:
        """Undistort and area-shrink the frame to about the finest matching resolution."""
        img = self._undistort(gray)
        valid = self._undistort.valid
        cam = self._undistort.ideal
        cam_gsd = height_agl_m / math.sqrt(cam.fx * cam.fy)
        shrink = int(gsd0 / cam_gsd)
        if shrink >= 2:
            cam = cam.scaled(1.0 / shrink)
            size = (cam.width, cam.height)
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            valid = cv2.resize(valid, size, interpolation=cv2.INTER_AREA)
            valid = np.where(valid == 255, 255, 0).astype(np.uint8)
        return img, valid, cam

    def _coarse_scan(self, plan: _Plan, hyps: list[tuple[float, float]]) -> _Scan:
        """A checked search of the whole prior window at the coarse level."""
        return self._search(plan.view, hyps, plan.dec_c, plan.col0, plan.row0, plan.search_m,
                            check=True)

    def _search(
        self,
        view: _View,
        hyps: list[tuple[float, float]],
        dec: int,
        col0: float,
        row0: float,
        search_m: float,
        check: bool,
    ) -> _Scan:
        """Correlate the frame for each (yaw offset, height) over the window around (col0, row0)."""
        cfg = self.config
        a = np.linalg.inv(view.jac) * dec  # (n, e) m per template px
        grid = template_grid(view.cam, view.roll, view.pitch,
                             [(view.yaw + d, h) for d, h in hyps], a)
        r_px = search_m * math.sqrt(abs(np.linalg.det(view.jac)))  # in level-0 px
        c_lo = math.floor(col0 - r_px - grid.nadir_j * dec) - dec
        r_lo = math.floor(row0 - r_px - grid.nadir_i * dec) - dec
        w0 = math.ceil(2 * r_px + grid.width * dec) + 2 * dec
        h0 = math.ceil(2 * r_px + grid.height * dec) + 2 * dec
        win = self.map.read(c_lo, r_lo, w0, h0, dec)
        if check and win.valid.mean() < cfg.min_map_valid:
            raise NoFix(f"no map coverage: {100 * win.valid.mean():.0f} % of the search window")
        sfield = orientation_field(win.image, win.valid, cfg.blur_sigma_px, cfg.saturation)
        if check and sfield.mean_energy < 0.3 * cfg.min_frame_texture:
            raise NoFix("low texture: the map window has no usable edges")
        peaks = []
        for d, h in hyps:
            tpl, tvalid = orthorectify(view.image, view.valid, view.cam, view.roll, view.pitch,
                                       view.yaw + d, h, grid)
            tfield = orientation_field(tpl, tvalid, cfg.blur_sigma_px, cfg.saturation)
            if check and tfield.mean_energy < cfg.min_frame_texture:
                raise NoFix(f"low texture: frame edge energy {tfield.mean_energy:.3f}")
            if tfield.support.sum() < 0.1 * tfield.support.size:
                raise NoFix("bad image: too little of the frame maps onto the ground")
            peak = _peak(correlate(sfield, tfield, cfg.min_overlap), cfg.exclusion_px)
            peaks.append(replace(peak, edges=int((tfield.energy > 0.25).sum())))
        return _Scan(peaks, win, grid)

    def _covariance(self, fine: _Fine, dec: int, ne_per_px0: np.ndarray) -> np.ndarray:
        """(n, e, heading) covariance: score noise over curvature (cf. Cramer-Rao for a peak)."""
        cfg = self.config
        peak, scores, k, step_rad = fine.peak, fine.scan.scores, fine.scan.best_k, fine.step
        hess = -peak.hess
        floor_px2 = cfg.min_sigma_px**2
        try:
            if np.linalg.eigvalsh(0.5 * (hess + hess.T))[0] <= 1e-9:
                raise np.linalg.LinAlgError
            cov_px = cfg.cov_scale * peak.noise * np.linalg.inv(hess) + floor_px2 * np.eye(2)
        except np.linalg.LinAlgError:
            cov_px = (cfg.exclusion_px**2) * np.eye(2)
        a = ne_per_px0 * dec
        cov = np.zeros((3, 3))
        cov[:2, :2] = a @ cov_px @ a.T
        curv = 0.0
        if 0 < k < len(scores) - 1:
            curv = (2 * scores[k] - scores[k - 1] - scores[k + 1]) / step_rad**2
        var_h = cfg.cov_scale * peak.noise / curv if curv > 1e-9 else (2 * step_rad) ** 2
        cov[2, 2] = var_h + math.radians(cfg.min_sigma_heading_deg) ** 2
        return cov


def _check_attitude(attitude_rad: Sequence[float]) -> tuple[float, float, float]:
    try:
        roll, pitch, yaw = (float(x) for x in attitude_rad)
    except (TypeError, ValueError) as exc:
        raise NoFix("bad input: attitude must be (roll, pitch, yaw) in rad") from exc
    if not all(math.isfinite(x) for x in (roll, pitch, yaw)):
        raise NoFix("bad input: attitude is not finite")
    return roll, pitch, yaw


def _check_prior_cov(cov_prior: np.ndarray) -> float:
    """The prior's largest position sigma (m); the covariance must be a finite PSD 2x2."""
    cov_prior = np.asarray(cov_prior, float)
    if cov_prior.shape != (2, 2) or not np.all(np.isfinite(cov_prior)):
        raise NoFix("bad input: prior covariance must be a finite 2x2 matrix")
    eig = np.linalg.eigvalsh(0.5 * (cov_prior + cov_prior.T))
    if eig[0] < 0:
        raise NoFix("bad input: prior covariance is not positive semi-definite")
    return math.sqrt(max(eig[1], 0.0))


def _pow2_at_least(x: float) -> int:
    """Smallest power of two >= x (at least 1)."""
    return 1 if x <= 1 else 1 << math.ceil(math.log2(x) - 1e-9)


def _heading_radius_px(fp_ne: np.ndarray, jac: np.ndarray, dec: int) -> float:
    """Largest distance of the footprint from its nadir in matching-level pixels."""
    return max(float(np.linalg.norm(fp_ne @ jac.T, axis=1).max()) / dec, 1.0)


def _rivals(
    peaks: list[_Peak], best_k: int, offsets: list[float], exclusion_px: float
) -> list[_Rival]:
    """Rival maxima (score, yaw offset, j, i), strongest first, one per place.

    They are the best heading's other local maxima and the peaks of headings more than one step
    away that lie elsewhere; maxima within ``exclusion_px`` of a stronger one are the same place.
    """
    best = peaks[best_k]
    cands = [(s, offsets[best_k], j, i) for s, j, i in best.rivals]
    cands += [(p.score, offsets[k], p.j, p.i) for k, p in enumerate(peaks)
              if abs(k - best_k) > 1 and _far(p, best, exclusion_px)]
    kept: list[_Rival] = []
    for c in sorted(cands, reverse=True):
        if all(math.hypot(c[2] - q[2], c[3] - q[3]) > exclusion_px for q in kept):
            kept.append(c)
    return kept


def _far(p: _Peak, q: _Peak, radius: float) -> bool:
    return math.hypot(p.j - q.j, p.i - q.i) > radius


def _parabola_offset(values: Sequence[float], k: int) -> float:
    """Sub-sample offset of a maximum from a parabola through samples k-1, k, k+1."""
    if k <= 0 or k >= len(values) - 1:
        return 0.0
    a, b, c = values[k - 1], values[k], values[k + 1]
    den = a - 2 * b + c
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0


def _peak(score: np.ndarray, exclusion_px: float) -> _Peak:
    """Best peak with a sub-pixel quadratic fit, its Hessian, strongest rival maxima and noise."""
    i, j = np.unravel_index(int(np.argmax(score)), score.shape)
    s0 = float(score[i, j])
    h, w = score.shape
    # The surface is 0 exactly where it was not scored (too little overlap with valid map).
    on_border = not (0 < i < h - 1 and 0 < j < w - 1) or bool(
        np.any(score[i - 1:i + 2, j - 1:j + 2] == 0.0))
    dj = di = 0.0
    hess = np.zeros((2, 2))
    if 0 < i < h - 1 and 0 < j < w - 1:
        n = score[i - 1:i + 2, j - 1:j + 2].astype(np.float64)
        gx, gy = 0.5 * (n[1, 2] - n[1, 0]), 0.5 * (n[2, 1] - n[0, 1])
        hxx = n[1, 2] + n[1, 0] - 2 * s0
        hyy = n[2, 1] + n[0, 1] - 2 * s0
        hxy = 0.25 * (n[2, 2] - n[2, 0] - n[0, 2] + n[0, 0])
        hess = np.array([[hxx, hxy], [hxy, hyy]])
        if np.linalg.det(hess) > 0 and hxx < 0:
            dj, di = np.clip(-np.linalg.solve(hess, [gx, gy]), -1.0, 1.0)
    yy, xx = np.ogrid[:h, :w]
    far = (yy - i) ** 2 + (xx - j) ** 2 > exclusion_px**2
    local_max = score >= cv2.dilate(score, np.ones((5, 5), np.uint8))
    ri, rj = np.nonzero(far & local_max)
    order = np.argsort(score[ri, rj])[::-1][:_N_RIVALS]
    rivals = tuple((float(score[ri[k], rj[k]]), float(rj[k]), float(ri[k])) for k in order)
    rest = score[far]
    noise = float(1.4826 * np.median(np.abs(rest - np.median(rest)))) if rest.size else 0.0
    return _Peak(s0, float(j + dj), float(i + di), hess, rivals, max(noise, 1e-4),
                 on_border=on_border)
