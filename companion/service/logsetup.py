"""Structured logging: every service record is an event with fields, as key=value or JSON lines.

``event(log, name, **fields)`` logs one record; the formatter chosen by ``logging.format`` renders
it as ``ts=... level=info logger=... event=name k=v ...`` or as one JSON object per line, so the
output is both readable on a console and parseable by a log collector.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from typing import Any

from companion.service.config import LoggingConfig


def event(log: logging.Logger, name: str, level: int = logging.INFO, **fields: Any) -> None:
    """Log event ``name`` with ``fields`` (kept structured for the formatter)."""
    if log.isEnabledFor(level):
        log.log(level, name, extra={"fields": fields})


def _plain(value: Any) -> Any:
    if isinstance(value, float):
        return round(value, 6) if math.isfinite(value) else str(value)
    if isinstance(value, int | str | bool) or value is None:
        return value
    return str(value)


def _record_fields(record: logging.LogRecord) -> dict[str, Any]:
    ts = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
    out: dict[str, Any] = {
        "ts": f"{ts}.{int(record.msecs):03d}Z",
        "level": record.levelname.lower(),
        "logger": record.name,
    }
    fields = getattr(record, "fields", None)
    if fields is None:
        out["msg"] = record.getMessage()
    else:
        out["event"] = record.msg
        out.update({k: _plain(v) for k, v in fields.items()})
    if record.exc_info:
        out["exc"] = logging.Formatter().formatException(record.exc_info)
    return out


class KeyValueFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        parts = []
        for k, v in _record_fields(record).items():
            text = str(v)
            if not text or any(c in text for c in ' "='):
                text = json.dumps(text)
            parts.append(f"{k}={text}")
        return " ".join(parts)


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return json.dumps(_record_fields(record))


def configure_logging(cfg: LoggingConfig, verbose: int = 0) -> None:
    """Install the configured formatter on the root logger (``-v`` lowers the level)."""
    level = getattr(logging, cfg.level.upper())
    if verbose:
        level = min(level, logging.DEBUG if verbose > 1 else logging.INFO)
    handler: logging.Handler = (
        logging.FileHandler(cfg.file) if cfg.file else logging.StreamHandler(sys.stderr)
    )
    handler.setFormatter(JsonFormatter() if cfg.format == "json" else KeyValueFormatter())
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
