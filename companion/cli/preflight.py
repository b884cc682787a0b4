"""What a configuration needs from the machine, checked before anything starts: the files it
names must exist and be readable, the folders it writes to writable, the map and calibration
loadable. ``config --check`` reports all of it, so "ok" means ``run`` will not refuse or crash on
a file; ``run`` checks the cheap part itself before it opens the link."""

from __future__ import annotations

import errno
import os
import socket
from pathlib import Path

from companion.cli.paths import output_problem
from companion.service.config import ServiceConfig


def _unreadable(path: str) -> str | None:
    p = Path(path)
    if not p.exists():
        return f"{path} does not exist"
    if not p.is_file():
        return f"{path} is not a file"
    if not os.access(p, os.R_OK):
        return f"{path} is not readable"
    return None


def file_problems(cfg: ServiceConfig) -> list[str]:
    """``key: reason`` for each file or folder of ``cfg`` that is missing or unusable (cheap:
    nothing is opened but the files' metadata)."""
    out: list[str] = []
    if cfg.logging.file and (why := output_problem(Path(cfg.logging.file))):
        out.append(f"logging.file: {why}")
    if cfg.recorder.enabled and (why := output_problem(Path(cfg.recorder.directory),
                                                        folder=True)):
        out.append(f"recorder.directory: {why}")
    mqtt = cfg.telemetry.mqtt
    for key in ("ca_file", "cert_file", "key_file", "password_file"):
        if getattr(mqtt, key) and (why := _unreadable(getattr(mqtt, key))):
            out.append(f"telemetry.mqtt.{key}: {why}")
    source = cfg.camera.source
    if source.startswith("dir:") and not Path(source[4:]).is_dir():
        out.append(f"camera.source: folder {source[4:]} does not exist")
    if cfg.camera.calibration and (why := _unreadable(cfg.camera.calibration)):
        out.append(f"camera.calibration: {why}")
    return out


def listen_problem(connect: str) -> str | None:
    """Why ``udpin:``/``tcpin:`` cannot listen on its address (another program holds it), or
    None. UDP is bound without SO_REUSEADDR: a second program sharing the port would take the
    autopilot's datagrams from us, and that is a misconfiguration too."""
    scheme, _, rest = connect.partition(":")
    if scheme not in ("udpin", "tcpin"):
        return None
    host, _, port = rest.rpartition(":")
    kind = socket.SOCK_DGRAM if scheme == "udpin" else socket.SOCK_STREAM
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, kind) as sock:
            if kind == socket.SOCK_STREAM:  # as pymavlink does: a TIME_WAIT port is usable
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((host, int(port)))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            return f"link.connect: {host}:{port} is already in use by another program"
        return f"link.connect: cannot listen on {host}:{port}: {exc.strerror or exc}"
    except ValueError:  # a malformed string: LinkOptions names it
        return None
    return None


def vision_problems(cfg: ServiceConfig) -> list[str]:
    """``key: reason`` when the map or the calibration that ``run`` would load cannot be: the
    map's tiles are checked as at start (``MapStore.open``). Checked when vision would run or
    a map is named."""
    if not (cfg.vision.map or (cfg.vision.enabled and cfg.camera.source not in ("", "none"))):
        return []
    from companion.service.vision_worker import default_calibration
    from companion.shipped import shipped
    from companion.vision.camera import load_calibration
    from companion.vision.mapstore import MapStore

    out: list[str] = []
    try:
        MapStore.open(cfg.vision.map or shipped("maps", "naip2020"))
    except (OSError, ValueError) as exc:
        out.append(f"vision.map: {exc}")
    calibration = cfg.camera.calibration or str(default_calibration())
    if _unreadable(calibration) is None:  # else file_problems names it
        try:
            load_calibration(calibration)
        except (OSError, ValueError) as exc:
            out.append(f"camera.calibration: {exc}")
    return out
