"""The matcher's tuning: the ``[vision.matcher]`` section of the service's file.

A section of the configuration kit (``companion.config``), kept apart from the matcher so that
reading a configuration does not load OpenCV and the maps.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from companion.config import ConfigError, check_section, option, section_from_dict

SECTION = "vision.matcher"


@dataclass(frozen=True)
class MatcherConfig:
    """``SceneMatcher`` tuning (docs/vision.md has the reasoning); checked on construction."""

    coarse_template_px: int = option(140, "longest template side at the coarse matching level "
                                          "(px): it chooses the coarse map level", min=32)
    fine_template_px: int = option(280, "longest template side at the fine level (px), at least "
                                        "coarse_template_px")
    search_sigma: float = option(3.0, "search half-width around the prior, in prior position "
                                      "sigmas", gt=0)
    max_search_px: int = option(200, "largest search half-width (coarse px): bounds the time",
                                min=1)
    heading_search_deg: float = option(6.0, "INS yaw uncertainty searched, +/- (deg)",
                                       min=0, max=45)
    height_search_frac: float = option(0.0, "relative height-above-ground uncertainty searched, "
                                            "+/- (0 = off; for heights above take-off)",
                                       min=0, max=0.5)
    heading_step_px: float = option(1.5, "heading hypothesis step: the template's rim moves at "
                                         "most this many pixels", gt=0)
    blur_sigma_px: float = option(0.7, "smoothing before gradients (matching-level px)", min=0)
    saturation: float = option(1.0, "edge-weight knee, multiple of the median gradient", gt=0)
    min_overlap: float = option(0.15, "share of the template that must fall on valid map",
                                min=0, max=1)
    min_frame_texture: float = option(0.02, "mean edge energy the orthorectified frame needs "
                                            "(else 'low texture')", min=0, max=1)
    min_map_valid: float = option(0.05, "share of the search window with map data (else 'no map "
                                        "coverage')", min=0, max=1)
    min_peak: float = option(0.14, "normalised orientation correlation accepted without "
                                   "verification", min=0, max=1)
    min_verified_peak: float = option(0.10, "weaker peaks down to this are verified at the fine "
                                            "level (at most min_peak; below: 'weak match')",
                                      min=0, max=1)
    max_peak_ratio: float = option(0.75, "a coarse rival above this share of the best peak is "
                                         "verified at the fine level", min=0, max=1)
    max_fine_peak_ratio: float = option(0.75, "a verified rival above this share of the best's "
                                              "fine-level score: 'ambiguous'", min=0, max=1)
    min_fine_retention: float = option(0.65, "a verified fix keeps at least this share of its "
                                             "coarse score at the fine level", min=0, max=1)
    max_verified_rivals: int = option(2, "more coarse rivals than this needing verification: "
                                         "'ambiguous'", min=0)
    exclusion_px: float = option(4.0, "radius around the best peak not counted as a rival (px)",
                                 gt=0)
    stable_px: float = option(2.0, "the peak may move this far between adjacent heading "
                                   "hypotheses (px; else 'unstable')", gt=0)
    max_tilt_deg: float = option(35.0, "frames tilted more than this from straight down are "
                                       "refused (deg)", gt=0, lt=80)
    cov_scale: float = option(0.2, "calibrates the curvature covariance (see docs/vision.md)",
                              gt=0)
    attitude_sigma_deg: float = option(
        0.0, "INS roll/pitch 1-sigma moving the fix by height x tilt (deg); 0 because the service "
             "adds the filter's own attitude covariance; set it when matching standalone", min=0)
    map_sigma_m: float = option(0.0, "the map's own georeferencing 1-sigma (m, from its accuracy "
                                     "statement)", min=0)
    min_sigma_px: float = option(0.3, "floor on the position sigma (fine-level px)", gt=0)
    min_sigma_heading_deg: float = option(0.1, "floor on the heading sigma (deg)", gt=0)

    def __post_init__(self) -> None:
        check_section(SECTION, self)
        if self.fine_template_px < self.coarse_template_px:
            raise ConfigError(f"{SECTION}.fine_template_px",
                              f"{self.fine_template_px} must be >= coarse_template_px")
        if self.min_verified_peak > self.min_peak:
            raise ConfigError(f"{SECTION}.min_verified_peak",
                              f"{self.min_verified_peak} must be <= min_peak")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MatcherConfig:
        """Build from a TOML table; unknown keys and bad values raise ``ConfigError``."""
        return section_from_dict(SECTION, cls, d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
