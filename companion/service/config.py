"""The service's one configuration object, read from one TOML file and validated up front.

Every option lives in a frozen section dataclass whose field metadata carries its documentation,
so ``companion config --print-default`` (``default_toml()``) prints every default with its meaning
and can never drift from the code. Errors raise ``ConfigError`` naming the dotted key and why.
The ``[nav]`` table is handed to ``NavParams.from_dict`` and ``[vision.matcher]`` to the matcher's
own validated config, so each part keeps its own rules.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.config import ConfigError, option, section_from_dict, section_toml, toml_value
from companion.core.initializer import InitConfig
from companion.nav.params import NavParams
from companion.recorder.config import RecorderConfig
from companion.telemetry.config import MqttConfig


@dataclass(frozen=True)
class LinkConfig:
    connect: str = option(
        "udpin:0.0.0.0:14550",
        "MAVLink connection string: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "tcpin:HOST:PORT, or a serial device path (baud below)",
    )
    baud: int = option(921600, "serial baud rate (serial devices only)", gt=0)
    system_id: int = option(0, "vehicle system id; 0 = learn it from the autopilot's HEARTBEAT",
                            min=0, max=255)
    component_id: int = option(197, "our component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)",
                               min=1, max=255)
    imu_rate_hz: float = option(200.0, "IMU stream rate requested from the autopilot", gt=0, max=1000)
    gnss_rate_hz: float = option(5.0, "GPS_RAW_INT stream rate requested", gt=0, max=50)
    attitude_rate_hz: float = option(10.0, "ATTITUDE stream rate requested (initial attitude)",
                                     gt=0, max=400)
    geoid_undulation_m: float = option(
        0.0, "geoid height N (m): ellipsoidal height = GPS_RAW_INT MSL altitude + N"
    )
    signing_key_file: str = option("", "file with a 32-byte MAVLink 2 signing key (hex or raw); "
                                       "empty = unsigned")
    timeout_s: float = option(3.0, "no message for this long = link lost; reconnect", gt=0)
    reconnect_s: float = option(1.0, "delay between reconnection attempts", gt=0)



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
    max_frame_age_s: float = option(0.5, "frames older than this when the matcher is free are "
                                          "dropped (counted): a slow match never queues up", gt=0)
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
    matcher: dict[str, Any] = field(
        default_factory=dict,
        metadata={"doc": "matcher options (see docs/vision.md); empty = defaults"},
    )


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
        False, "switch ArduPilot's EKF source set when GNSS is judged lost/spoofed, and back"
    )
    ekf_source_set_gnss: int = option(1, "source set using GNSS", min=1, max=3)
    ekf_source_set_vision: int = option(2, "source set using external navigation", min=1, max=3)
    ekf_switch_back_s: float = option(10.0, "GNSS must be good this long before switching back",
                                      gt=0)
    diverged_sigma_m: float = option(1000.0, "filter horizontal 1-sigma above this: diverged",
                                     gt=0)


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
    mqtt: dict[str, Any] = field(
        default_factory=dict,
        metadata={"doc": "broker and publisher options: url, vehicle, password_file, ca_file, "
                         "state_rate_hz, ... (see docs/telemetry.md); empty = defaults"},
    )


SECTIONS: dict[str, type] = {
    "link": LinkConfig,
    "init": InitConfig,
    "camera": CameraConfig,
    "vision": VisionConfig,
    "output": OutputConfig,
    "health": HealthConfig,
    "logging": LoggingConfig,
    "telemetry": TelemetryConfig,
    "recorder": RecorderConfig,
}


@dataclass(frozen=True)
class ServiceConfig:
    link: LinkConfig = field(default_factory=LinkConfig)
    init: InitConfig = field(default_factory=InitConfig)
    nav: NavParams = field(default_factory=NavParams)
    camera: CameraConfig = field(default_factory=CameraConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    health: HealthConfig = field(default_factory=HealthConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)








def _nav_from_dict(data: Any) -> NavParams:
    if not isinstance(data, dict):
        raise ConfigError("nav", "must be a table")
    try:
        return NavParams.from_dict(data)
    except (ValueError, TypeError) as exc:
        key, _, reason = str(exc).partition(": ")
        raise ConfigError(f"nav.{key}", reason or str(exc)) from exc


def config_from_dict(data: dict[str, Any]) -> ServiceConfig:
    """Validate a parsed TOML document into a ``ServiceConfig``; missing keys take defaults."""
    for key in data:
        if key not in SECTIONS and key != "nav":
            raise ConfigError(key, f"unknown section (known: nav, {', '.join(SECTIONS)})")
    kwargs: dict[str, Any] = {"nav": _nav_from_dict(data.get("nav", {}))}
    for name, cls in SECTIONS.items():
        kwargs[name] = section_from_dict(name, cls, data.get(name, {}))
    cfg = ServiceConfig(**kwargs)
    mqtt_config(cfg)  # a telemetry typo fails at load, not silently in flight
    if cfg.health.ekf_source_set_gnss == cfg.health.ekf_source_set_vision:
        raise ConfigError("health.ekf_source_set_vision", "must differ from ekf_source_set_gnss")
    return cfg


def mqtt_config(cfg: ServiceConfig, url: str | None = None) -> MqttConfig | None:
    """The publisher's configuration from ``[telemetry]``, the broker of ``url`` (``--mqtt``)
    over it; None when telemetry is off and no ``url`` is given."""
    try:
        mqtt = MqttConfig.from_dict(cfg.telemetry.mqtt)
    except ValueError as exc:
        key, _, reason = str(exc).partition(": ")
        if key.startswith("mqtt url"):  # parse_mqtt_url names the URL, not the key
            key, reason = "url", str(exc)
        raise ConfigError(f"telemetry.mqtt.{key}", reason or str(exc)) from exc
    if url is not None:
        try:
            return mqtt.with_url(url)
        except ValueError as exc:
            raise ConfigError("--mqtt", str(exc)) from exc
    return mqtt if cfg.telemetry.enabled else None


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
    return config_from_dict(data)








def default_toml() -> str:
    """A complete, commented default configuration that ``load_config`` parses back."""
    out = [
        "# companion service configuration (every key optional; these are the defaults).",
        "# Units are in the key names; heights are WGS-84 ellipsoidal.",
        "",
    ]
    for name in ("link", "init"):
        out += section_toml(name, SECTIONS[name])
    out += ["# navigation filter tuning: paper Table 1 (see docs/filter.md); SI units", "[nav]"]
    out += [f"{k} = {toml_value(v)}" for k, v in NavParams().to_dict().items()]
    out.append("")
    for name, cls in SECTIONS.items():
        if name not in ("link", "init"):
            out += section_toml(name, cls)
    return "\n".join(out).rstrip() + "\n"
