"""Gradient-orientation correlation: a contrast-invariant dense matching score.

Across seasons and years field colours change and even invert (a crop brighter than the road
one year, darker the next) while shorelines, roads and field boundaries stay put. Correlating
the *doubled-angle* gradient orientation field, ``w exp(2i theta)``, rather than intensities keeps
the edges and discards their contrast and sign: orientation correlation (A. J. Fitch, A. Kadyrov,
W. J. Christmas, J. Kittler, "Orientation correlation", BMVC 2002), here with doubled angles so a
contrast reversal scores like a match. Weights ``w = m / sqrt(m^2 + c^2)`` saturate strong edges
so a single high-contrast shore does not drown the rest, and fade sensor noise in flat areas.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_KERNEL3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class OrientationField:
    """Real and imaginary parts of ``w exp(2i theta)``, energy ``w^2`` and support mask."""

    re: np.ndarray
    im: np.ndarray
    energy: np.ndarray
    support: np.ndarray  # float32 0/1: where the field is defined

    @property
    def total_energy(self) -> float:
        return float(self.energy.sum())

    @property
    def mean_energy(self) -> float:
        """Mean edge energy over the support, in [0, 1]: a texture measure."""
        n = float(self.support.sum())
        return self.total_energy / n if n > 0 else 0.0


def orientation_field(
    image: np.ndarray, valid: np.ndarray, blur_sigma_px: float, saturation: float
) -> OrientationField:
    """Doubled-angle orientation field of a gray image; zero outside ``valid`` (eroded 2 px).

    ``saturation`` sets ``c`` as a multiple of the median gradient magnitude over the support,
    which makes the weights independent of the image's overall contrast.
    """
    f = image.astype(np.float32)
    if blur_sigma_px > 0:
        f = cv2.GaussianBlur(f, (0, 0), blur_sigma_px)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    m2 = gx * gx + gy * gy
    support = cv2.erode(valid.astype(np.uint8), _KERNEL3, iterations=2).astype(bool)
    if not support.any():
        z = np.zeros_like(f)
        return OrientationField(z, z, z, z)
    c = saturation * float(np.median(np.sqrt(m2[support]))) + 1e-3
    inv = 1.0 / (np.sqrt(m2 + c * c) * np.sqrt(m2 + 1e-12))  # w / m^2 with w = m / sqrt(m^2+c^2)
    inv[~support] = 0.0
    re = (gx * gx - gy * gy) * inv
    im = (2.0 * gx * gy) * inv
    return OrientationField(re, im, re * re + im * im, support.astype(np.float32))


def correlate(
    search: OrientationField, template: OrientationField, min_overlap: float
) -> np.ndarray:
    """Masked normalised orientation correlation of ``template`` at every position in ``search``.

    ``score = sum Re(conj(T) S) / sqrt(sum_overlap |T|^2 * sum_overlap |S|^2)`` over the pixels
    where both are defined (a masked normalised cross-correlation, Padfield, IEEE TIP 2012), so
    frame content over map nodata (trees a point-cloud map could not see) neither helps nor
    hurts; it lies in [-1, 1] (Cauchy-Schwarz). Positions where less than ``min_overlap`` of
    the template's support falls on valid map score 0. Output shape follows
    ``cv2.matchTemplate``.
    """
    num = cv2.matchTemplate(search.re, template.re, cv2.TM_CCORR)
    num += cv2.matchTemplate(search.im, template.im, cv2.TM_CCORR)
    e_search = cv2.matchTemplate(search.energy, template.support, cv2.TM_CCORR)
    e_tpl = cv2.matchTemplate(search.support, template.energy, cv2.TM_CCORR)
    overlap = cv2.matchTemplate(search.support, template.support, cv2.TM_CCORR)
    n_t = float(template.support.sum())
    floor = 1e-3 * max(template.total_energy, 1e-6)
    score = num / np.sqrt(np.maximum(e_search, floor) * np.maximum(e_tpl, floor))
    score[(overlap < min_overlap * n_t) | (e_search < floor) | (e_tpl < floor)] = 0.0
    return score
