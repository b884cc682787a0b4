"""The service's one configuration object, read from one TOML file and validated up front.

``ServiceConfig`` is a section of the configuration kit (``companion.config``) whose fields are
the file's tables; each part owns its own section: ``[link]`` is the link's ``LinkOptions``,
``[init]`` the initializer's ``InitConfig``, ``[nav]`` the filter's ``NavParams`` (read by its
``from_dict``), ``[vision.matcher]`` the matcher's ``MatcherConfig``, ``[telemetry.mqtt]`` the
publisher's ``MqttConfig`` (read by its ``from_dict``, ``url`` included) and ``[recorder]`` the
recorder's ``RecorderConfig``; the rest of the service's own options are the sections below.
Every field's metadata carries its documentation, so ``companion config --print-default``
(``default_toml()``) prints every default with its meaning and can never drift from the code.
Errors raise ``ConfigError`` naming the dotted key and why.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.config import ConfigError, option, section_from_dict, section_toml, table
from companion.core.initializer import InitConfig
from companion.mavlink.options import LinkOptions
from companion.nav.params import NavParams
from companion.recorder.config import RecorderConfig
from companion.telemetry.config import MqttConfig
from companion.vision.config import MatcherConfig


@dataclass(frozen=True)
class CameraConfig:
    source: str = option(
        "none",
        "frame source: none; an OpenCV device index (\"0\"); gst:PIPELINE; an rtsp:// or "
        "http:// URL; a video file; dir:PATH (images named by capture time in s); sim",
    )
    calibration: str = option("", "OpenCV FileStorage YAML with camera_matrix, "
                                  "distortion_coefficients, image_width, image_height; "
                                  "empty = the shipped sim camera calibration")
    fps: float = option(5.0, "frames per second taken from the source (others skipped)", gt=0)
    mount_rpy_deg: tuple[float, float, float] = option(
        (0.0, 0.0, 0.0),
        "camera mounting rotation from the looking-down, image-top-forward default "
        "(roll, pitch, yaw, deg)",
    )


@dataclass(frozen=True)
class VisionConfig:
    enabled: bool = option(True, "run map matching when a camera is configured")
    map: str = option("", "map tiles folder or GeoTIFF; empty = the shipped sample map "
                          "(maps/naip2020)")
    ground_height_m: float = option(
        float("nan"),
        "ground ellipsoidal height (flat-ground model); nan = 0 (heights then count as "
        "above the ground)",
    )
    max_frame_age_s: float = option(0.5, "frames older than this (behind the newest navigation "
                                          "state) when the matcher is free are dropped (counted): "
                                          "a slow match never queues up", gt=0)
    min_height_agl_m: float = option(50.0, "no matching below this height above ground", gt=0)
    min_tilt_sigma_deg: float = option(
        0.0, "floor on the INS tilt sigma the vision consistency checks add to each fix's "
             "covariance (a tilt error moves a down-looking fix by height x tilt: 13 m per "
             "degree at 750 m); 0 = trust the filter's attitude covariance", min=0, max=10)
    min_prior_sigma_m: float = option(
        15.0, "floor on the prior position sigma handed to the matcher: it searches at least "
              "3x this around the estimate, so an overconfident filter cannot narrow the search "
              "away from the truth", gt=0)
    stale_s: float = option(10.0, "no accepted fix for this long: vision health 'stale'", gt=0)
    map_accuracy_m: float = option(
        2.45, "the map's absolute georeferencing 1-sigma per axis (m): an error every fix on it "
              "shares, so the GNSS-vs-map check does not average it away (NAIP's statement, 95 "
              "% of points within 6 m of true ground, is 2.45 m; the 2017 and 2020 images of "
              "the sample map differ by 2-3 m)", min=0)
    matcher: MatcherConfig = table(MatcherConfig, "scene matcher tuning (see docs/vision.md)")


@dataclass(frozen=True)
class OutputConfig:
    message: str = option(
        "vision_position_estimate",
        "what is sent to the autopilot",
        choices=("vision_position_estimate", "external_position_estimate", "gps_input",
                 "odometry", "none"),
    )
    rate_hz: float = option(20.0, "output rate (decimated on IMU time)", gt=0, max=400)
    min_sigma_m: float = option(0.2, "floor on the reported horizontal 1-sigma", gt=0)


@dataclass(frozen=True)
class HealthConfig:
    named_value_rate_hz: float = option(1.0, "NAMED_VALUE_FLOAT health values per second", gt=0)
    statustext: bool = option(True, "send a STATUSTEXT on every health change")
    ekf_source_switch: bool = option(
        False, "switch the autopilot's EKF source when GNSS is judged lost/spoofed, and back "
        "(ArduPilot: source set; PX4: EKF2_GPS_CTRL)"
    )
    ekf_source_set_gnss: int = option(1, "source set using GNSS", min=1, max=3)
    ekf_source_set_vision: int = option(2, "source set using external navigation", min=1, max=3)
    px4_gps_ctrl: int = option(7, "PX4: EKF2_GPS_CTRL put back with GNSS (0 while on vision)",
                               min=1, max=15)
    ekf_switch_back_s: float = option(10.0, "GNSS must be good this long before switching back",
                                      gt=0)
    diverged_sigma_m: float = option(1000.0, "filter horizontal 1-sigma above this: diverged",
                                     gt=0)

    def __post_init__(self) -> None:
        if self.ekf_source_set_gnss == self.ekf_source_set_vision:
            raise ConfigError("health.ekf_source_set_vision",
                              "must differ from ekf_source_set_gnss")


@dataclass(frozen=True)
class LoggingConfig:
    level: str = option("info", "log level", choices=("debug", "info", "warning", "error"))
    format: str = option("kv", "kv = key=value lines, json = JSON lines", choices=("kv", "json"))
    file: str = option("", "log file; empty = stderr")
    status_s: float = option(10.0, "a status log line every this many seconds", gt=0)


@dataclass(frozen=True)
class TelemetryConfig:
    enabled: bool = option(False, "publish MQTT telemetry (state, fixes, health, events); "
                                  "--mqtt URL turns it on")
    mqtt: MqttConfig = table(
        MqttConfig,
        "broker and publisher (see docs/telemetry.md), defaults commented out: set only what you "
        "need. url = \"mqtt://[user[:pass]@]host[:port]\" (or mqtts://, TLS) fills host, port, "
        "tls, username and password; a key of those given beside it overrides it",
        parse=MqttConfig.from_dict, commented=True,
    )


@dataclass(frozen=True)
class ServiceConfig:
    """The whole file, one table per part."""

    link: LinkOptions = table(LinkOptions, "MAVLink connection to the autopilot")
    init: InitConfig = table(InitConfig, "filter start")
    nav: NavParams = table(NavParams, "navigation filter tuning: paper Table 1 (see "
                                      "docs/filter.md); SI units", parse=NavParams.from_dict)
    camera: CameraConfig = table(CameraConfig, "the camera: frame source, calibration, mounting")
    vision: VisionConfig = table(VisionConfig, "map matching")
    output: OutputConfig = table(OutputConfig, "navigation solution sent to the autopilot")
    health: HealthConfig = table(HealthConfig, "health reporting and the EKF source switch")
    logging: LoggingConfig = table(LoggingConfig, "log output")
    telemetry: TelemetryConfig = table(TelemetryConfig, "MQTT telemetry to the ground")
    recorder: RecorderConfig = table(RecorderConfig, "flight recorder (see docs/recorder.md)")


def config_from_dict(data: dict[str, Any]) -> ServiceConfig:
    """Validate a parsed TOML document into a ``ServiceConfig``; missing keys take defaults."""
    return section_from_dict("", ServiceConfig, data)


def mqtt_config(cfg: ServiceConfig, url: str | None = None) -> MqttConfig | None:
    """The publisher's configuration from ``[telemetry]``, the broker of ``url`` (``--mqtt``)
    over it; None when telemetry is off and no ``url`` is given."""
    if url is not None:
        try:
            return cfg.telemetry.mqtt.with_url(url)
        except ValueError as exc:
            raise ConfigError("--mqtt", str(exc)) from exc
    return cfg.telemetry.mqtt if cfg.telemetry.enabled else None


def load_config(path: str | Path | None) -> ServiceConfig:
    """Read and validate a TOML file (``None``: all defaults)."""
    if path is None:
        return ServiceConfig()
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError("file", f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("file", f"{path} is not valid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:  # TOML is UTF-8 text (TOML 1.0, "Spec")
        raise ConfigError("file", f"{path} is not a TOML text file: byte {exc.start} is not "
                                  "UTF-8") from None
    return config_from_dict(data)


def default_toml() -> str:
    """A complete, commented default configuration that ``load_config`` parses back."""
    out = [
        "# companion service configuration (every key optional; these are the defaults).",
        "# Units are in the key names; heights are WGS-84 ellipsoidal.",
        "",
        *section_toml("", ServiceConfig),
    ]
    return "\n".join(out).rstrip() + "\n"
