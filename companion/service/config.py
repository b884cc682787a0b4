"""The service's one configuration object, read from one TOML file and validated up front.

Every option lives in a frozen section dataclass whose field metadata carries its documentation,
so ``companion config --print-default`` (``default_toml()``) prints every default with its meaning
and can never drift from the code. Errors raise ``ConfigError`` naming the dotted key and why.
The ``[nav]`` table is handed to ``NavParams.from_dict`` and ``[vision.matcher]`` to the matcher's
own validated config, so each part keeps its own rules.
"""

from __future__ import annotations

import math
import textwrap
import tomllib
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, get_type_hints

from companion.nav.params import NavParams
from companion.recorder.config import RecorderConfig
from companion.telemetry.config import MqttConfig


class ConfigError(ValueError):
    """A configuration value is wrong: ``key`` is the dotted TOML key, the message says why."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


def _opt(default: Any, doc: str, **check: Any) -> Any:
    """A documented immutable option; ``check`` may hold ``min``, ``max``, ``choices``, ``gt``."""
    return field(default=default, metadata={"doc": doc, **check})


@dataclass(frozen=True)
class LinkConfig:
    connect: str = _opt(
        "udpin:0.0.0.0:14550",
        "MAVLink connection string: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "tcpin:HOST:PORT, or a serial device path (baud below)",
    )
    baud: int = _opt(921600, "serial baud rate (serial devices only)", gt=0)
    system_id: int = _opt(0, "vehicle system id; 0 = learn it from the autopilot's HEARTBEAT",
                          min=0, max=255)
    component_id: int = _opt(197, "our component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)",
                             min=1, max=255)
    imu_rate_hz: float = _opt(200.0, "IMU stream rate requested from the autopilot", gt=0, max=1000)
    gnss_rate_hz: float = _opt(5.0, "GPS_RAW_INT stream rate requested", gt=0, max=50)
    attitude_rate_hz: float = _opt(10.0, "ATTITUDE stream rate requested (initial attitude)",
                                   gt=0, max=400)
    geoid_undulation_m: float = _opt(
        0.0, "geoid height N (m): ellipsoidal height = GPS_RAW_INT MSL altitude + N"
    )
    signing_key_file: str = _opt("", "file with a 32-byte MAVLink 2 signing key (hex or raw); "
                                     "empty = unsigned")
    timeout_s: float = _opt(3.0, "no message for this long = link lost; reconnect", gt=0)
    reconnect_s: float = _opt(1.0, "delay between reconnection attempts", gt=0)


@dataclass(frozen=True)
class InitConfig:
    mode: str = _opt(
        "auto",
        "filter start: gnss = in flight from a good GNSS fix (attitude from the autopilot's "
        "ATTITUDE, else level with heading from course); static = coarse alignment at rest; "
        "auto = static if the vehicle is at rest, else gnss",
        choices=("auto", "gnss", "static"),
    )
    static_s: float = _opt(2.0, "averaging time of the static alignment", gt=0)
    heading_deg: float = _opt(float("nan"),
                              "heading for static alignment when nothing better is known "
                              "(nan = use the autopilot's ATTITUDE yaw)")
    max_sigma_h_m: float = _opt(10.0, "a fix worse than this (horizontal 1-sigma) cannot start "
                                      "the filter; the service waits, saying why", gt=0)
    min_fix_type: int = _opt(3, "GPS fix type needed to start (3 = 3D)", min=2, max=6)
    min_speed_mps: float = _opt(3.0, "ground speed above which GNSS course gives heading", gt=0)


@dataclass(frozen=True)
class CameraConfig:
    source: str = _opt(
        "none",
        "frame source: none; an OpenCV device index (\"0\"); gst:PIPELINE; an rtsp:// or "
        "http:// URL; a video file; dir:PATH (images named by capture time in s); sim",
    )
    calibration: str = _opt("", "OpenCV FileStorage YAML with camera_matrix, "
                                "distortion_coefficients, image_width, image_height; "
                                "empty = the shipped sim camera calibration")
    fps: float = _opt(5.0, "frames per second taken from the source (others skipped)", gt=0)
    mount_rpy_deg: tuple[float, float, float] = _opt(
        (0.0, 0.0, 0.0),
        "camera mounting rotation from the looking-down, image-top-forward default "
        "(roll, pitch, yaw, deg)",
    )


@dataclass(frozen=True)
class VisionConfig:
    enabled: bool = _opt(True, "run map matching when a camera is configured")
    map: str = _opt("", "map tiles folder or GeoTIFF; empty = the shipped sample map "
                        "(maps/naip2020)")
    ground_height_m: float = _opt(
        float("nan"),
        "ground ellipsoidal height (flat-ground model); nan = 0 (heights then count as "
        "above the ground)",
    )
    max_frame_age_s: float = _opt(0.5, "frames older than this when the matcher is free are "
                                        "dropped (counted): a slow match never queues up", gt=0)
    min_height_agl_m: float = _opt(50.0, "no matching below this height above ground", gt=0)
    min_tilt_sigma_deg: float = _opt(
        0.0, "floor on the INS tilt sigma the vision consistency checks add to each fix's "
             "covariance (a tilt error moves a down-looking fix by height x tilt: 13 m per "
             "degree at 750 m); 0 = trust the filter's attitude covariance", min=0, max=10)
    min_prior_sigma_m: float = _opt(
        15.0, "floor on the prior position sigma handed to the matcher: it searches at least "
              "3x this around the estimate, so an overconfident filter cannot narrow the search "
              "away from the truth", gt=0)
    stale_s: float = _opt(10.0, "no accepted fix for this long: vision health 'stale'", gt=0)
    matcher: dict[str, Any] = field(
        default_factory=dict,
        metadata={"doc": "matcher options (see docs/vision.md); empty = defaults"},
    )


@dataclass(frozen=True)
class OutputConfig:
    message: str = _opt(
        "vision_position_estimate",
        "what is sent to the autopilot",
        choices=("vision_position_estimate", "external_position_estimate", "gps_input",
                 "odometry", "none"),
    )
    rate_hz: float = _opt(20.0, "output rate (decimated on IMU time)", gt=0, max=400)
    min_sigma_m: float = _opt(0.2, "floor on the reported horizontal 1-sigma", gt=0)


@dataclass(frozen=True)
class HealthConfig:
    named_value_rate_hz: float = _opt(1.0, "NAMED_VALUE_FLOAT health values per second", gt=0)
    statustext: bool = _opt(True, "send a STATUSTEXT on every health change")
    ekf_source_switch: bool = _opt(
        False, "switch ArduPilot's EKF source set when GNSS is judged lost/spoofed, and back"
    )
    ekf_source_set_gnss: int = _opt(1, "source set using GNSS", min=1, max=3)
    ekf_source_set_vision: int = _opt(2, "source set using external navigation", min=1, max=3)
    ekf_switch_back_s: float = _opt(10.0, "GNSS must be good this long before switching back",
                                    gt=0)
    diverged_sigma_m: float = _opt(1000.0, "filter horizontal 1-sigma above this: diverged",
                                   gt=0)


@dataclass(frozen=True)
class LoggingConfig:
    level: str = _opt("info", "log level", choices=("debug", "info", "warning", "error"))
    format: str = _opt("kv", "kv = key=value lines, json = JSON lines", choices=("kv", "json"))
    file: str = _opt("", "log file; empty = stderr")
    status_s: float = _opt(10.0, "a status log line every this many seconds", gt=0)


@dataclass(frozen=True)
class TelemetryConfig:
    enabled: bool = _opt(False, "publish MQTT telemetry (state, fixes, health, events); "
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


def _coerce(key: str, value: Any, kind: Any) -> Any:
    """Check one value against its annotated type (ints are accepted where floats are)."""
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"{value!r} is not true/false")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"{value!r} is not an integer")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, f"{value!r} is not a number")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"{value!r} is not a string")
        return value
    if kind == tuple[float, float, float]:
        if not isinstance(value, list | tuple) or len(value) != 3:
            raise ConfigError(key, f"{value!r} is not a list of 3 numbers")
        return tuple(_coerce(key, v, float) for v in value)
    if kind == dict[str, Any]:
        if not isinstance(value, dict):
            raise ConfigError(key, f"{value!r} is not a table")
        return dict(value)
    raise TypeError(f"{key}: unsupported option type {kind}")


def _check_range(key: str, value: Any, meta: Any) -> None:
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(key, f"{value!r} is not one of {', '.join(meta['choices'])}")
    if isinstance(value, int | float) and not isinstance(value, bool):
        if any(k in meta for k in ("gt", "min", "max")) and not math.isfinite(value):
            raise ConfigError(key, f"{value!r} is not finite")
        if "gt" in meta and not value > meta["gt"]:
            raise ConfigError(key, f"{value!r} must be > {meta['gt']}")
        if "min" in meta and value < meta["min"]:
            raise ConfigError(key, f"{value!r} must be >= {meta['min']}")
        if "max" in meta and value > meta["max"]:
            raise ConfigError(key, f"{value!r} must be <= {meta['max']}")


def section_from_dict(name: str, cls: type, data: Any) -> Any:
    """Build one section dataclass from a TOML table, naming ``name.key`` in any error."""
    if not isinstance(data, dict):
        raise ConfigError(name, "must be a table")
    hints = get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    for key in data:
        if key not in known:
            raise ConfigError(f"{name}.{key}", f"unknown option (known: {', '.join(known)})")
    kwargs = {}
    for key, value in data.items():
        dotted = f"{name}.{key}"
        value = _coerce(dotted, value, hints[key])
        _check_range(dotted, value, known[key].metadata)
        kwargs[key] = value
    return cls(**kwargs)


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


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def _comment(text: str) -> list[str]:
    return ["# " + line for line in textwrap.wrap(text, 96)]


def _section_toml(name: str, cls: type) -> list[str]:
    lines = [f"[{name}]"]
    tables: list[str] = []
    for f in fields(cls):
        default = f.default_factory() if f.default is MISSING else f.default
        doc = f.metadata["doc"]
        if "choices" in f.metadata:
            doc += f" ({' | '.join(f.metadata['choices'])})"
        if isinstance(default, dict):
            tables += [*_comment(doc), f"[{name}.{f.name}]", ""]
            continue
        lines += [*_comment(doc), f"{f.name} = {_toml_value(default)}"]
    return [*lines, "", *tables]


def default_toml() -> str:
    """A complete, commented default configuration that ``load_config`` parses back."""
    out = [
        "# companion service configuration (every key optional; these are the defaults).",
        "# Units are in the key names; heights are WGS-84 ellipsoidal.",
        "",
    ]
    for name in ("link", "init"):
        out += _section_toml(name, SECTIONS[name])
    out += ["# navigation filter tuning: paper Table 1 (see docs/filter.md); SI units", "[nav]"]
    out += [f"{k} = {_toml_value(v)}" for k, v in NavParams().to_dict().items()]
    out.append("")
    for name, cls in SECTIONS.items():
        if name not in ("link", "init"):
            out += _section_toml(name, cls)
    return "\n".join(out).rstrip() + "\n"
