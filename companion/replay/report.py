"""``--report DIR``: plots (track, differences to the reference with +-3 sigma, innovations) and
a summary table as markdown and JSON, so a replay can be judged without opening the CSV."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import Transformer

from companion.logs.model import LogData, Reference
from companion.replay.compare import Comparison, summarize
from companion.replay.runner import ReplayResult


def _local_en(lat_deg: np.ndarray, lon_deg: np.ndarray, lat0: float, lon0: float) -> np.ndarray:
    """East/north metres for the track plot: azimuthal equidistant about the start (pyproj), so
    a long flight's track is not bent by a flat-Earth approximation."""
    to_local = Transformer.from_crs(
        "EPSG:4326", f"+proj=aeqd +lat_0={lat0} +lon_0={lon0} +datum=WGS84 +units=m",
        always_xy=True)
    return np.column_stack(to_local.transform(np.asarray(lon_deg), np.asarray(lat_deg)))


def build_summary(data: LogData, result: ReplayResult, comparison: Comparison | None,
                  init_mode: str) -> dict[str, Any]:
    innov = result.innovations
    nis = [i.nis for i in innov if i.accepted and math.isfinite(i.nis)]
    summary: dict[str, Any] = {
        "input": data.path, "format": data.format, "messages": data.messages,
        "imu_samples": len(data.imu), "gnss_fixes": len(data.gnss), "baro_samples": len(data.baro),
        "log_span_s": data.duration_s,
        "issues": [str(i) for i in data.issues],
        "init_mode": init_mode, "started_how": result.started_how,
        "start_t_s": result.start_t_s, "status": result.status,
        "estimates": len(result.estimates),
        "counters": result.counters, "filter_counters": result.filter_counters,
        "gnss_updates": len(innov), "gnss_accepted": sum(i.accepted for i in innov),
        "gnss_mean_nis": float(np.mean(nis)) if nis else math.nan,
        "speed_x_realtime": result.speed_x_realtime,
        "wheel_speeds": len(data.speed),
        "wheel_speed_scale": result.speed_scale,
        "wheel_speed_scale_sigma": result.speed_scale_sigma,
        "reference": None,
        "gnss_outages": [o.as_dict() for o in result.outages],
    }
    if comparison is not None and data.reference is not None:
        summary["reference"] = {"source": data.reference.source, **summarize(comparison)}
    return summary


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.4g}"
    return str(v)


def summary_markdown(summary: dict[str, Any]) -> str:
    lines = [f"# Replay of {summary['input']}", "",
             "| item | value |", "|---|---|"]
    for key in ("format", "messages", "imu_samples", "gnss_fixes", "log_span_s", "init_mode",
                "started_how", "start_t_s", "status", "estimates", "gnss_updates",
                "gnss_accepted", "gnss_mean_nis", "speed_x_realtime"):
        lines.append(f"| {key} | {_fmt(summary[key])} |")
    if summary["wheel_speeds"]:
        lines.append(f"| wheel_speeds | {summary['wheel_speeds']} |")
    if math.isfinite(summary["wheel_speed_scale"]):
        lines.append(f"| wheel speed scale error (1-sigma) | {summary['wheel_speed_scale']:+.4%} "
                     f"({summary['wheel_speed_scale_sigma']:.4%}) |")
    ref = summary["reference"]
    if ref:
        lines += ["", f"## Differences to {ref['source']} (estimate minus reference)", "",
                  "| quantity | value |", "|---|---|"]
        lines += [f"| {k} | {_fmt(v)} |" for k, v in ref.items() if k != "source"]
    else:
        lines += ["", "No reference solution in this log."]
    if summary["gnss_outages"]:
        lines += ["", "## GNSS outages (estimate minus the withheld fix at the end of each cut)",
                  "", "| cut s | fixes withheld | t s | horizontal error m | stated 1-sigma m "
                  "| within 3 sigma |", "|---|---|---|---|---|---|"]
        lines += [f"| {o['start_s']:g}-{o['end_s']:g} | {o['fixes_removed']} | {_fmt(o['t_s'])} "
                  f"| {_fmt(o['error_h_m'])} | {_fmt(o['sigma_h_m'])} | {o['within_3sigma']} |"
                  for o in summary["gnss_outages"]]
    lines += ["", "## Issues while reading", ""]
    lines += [f"- {i}" for i in summary["issues"]] or ["- none"]
    lines += ["", "## Counters", ""]
    lines += [f"- {k}: {v}" for k, v in sorted(summary["counters"].items())] or ["- none"]
    return "\n".join(lines) + "\n"


def _plot_track(ax: Any, data: LogData, result: ReplayResult, ref: Reference | None) -> None:
    est = result.estimates
    lat0, lon0 = float(est.col("lat_deg")[0]), float(est.col("lon_deg")[0])
    if ref is not None and np.isfinite(ref.lat_deg).any():
        en = _local_en(ref.lat_deg, ref.lon_deg, lat0, lon0)
        ax.plot(en[:, 0], en[:, 1], "k-", lw=1, label=ref.source)
    if data.gnss:
        g = _local_en(np.array([f.lat_deg for f in data.gnss]),
                      np.array([f.lon_deg for f in data.gnss]), lat0, lon0)
        ax.plot(g[:, 0], g[:, 1], "c.", ms=3, label="GNSS")
    en = _local_en(est.col("lat_deg"), est.col("lon_deg"), lat0, lon0)
    ax.plot(en[:, 0], en[:, 1], "r-", lw=1, label="estimate")
    ax.set_xlabel("east m")
    ax.set_ylabel("north m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7)
    ax.grid(True, alpha=0.3)


def _plot_differences(fig: Any, c: Comparison) -> None:
    names = [("north m", c.d_ned_m[:, 0], 0), ("east m", c.d_ned_m[:, 1], 1),
             ("down m", c.d_ned_m[:, 2], 2), ("vn m/s", c.d_vel_ned_mps[:, 0], 3),
             ("ve m/s", c.d_vel_ned_mps[:, 1], 4), ("vd m/s", c.d_vel_ned_mps[:, 2], 5),
             ("roll deg", c.d_euler_deg[:, 0], 6), ("pitch deg", c.d_euler_deg[:, 1], 7),
             ("yaw deg", c.d_euler_deg[:, 2], 8)]
    axes = fig.subplots(3, 3, sharex=True)
    for ax, (label, d, j) in zip(axes.T.ravel(), names, strict=True):
        ax.plot(c.t_s, d, "b-", lw=0.8)
        ax.plot(c.t_s, 3 * c.sigma[:, j], "r--", lw=0.6)
        ax.plot(c.t_s, -3 * c.sigma[:, j], "r--", lw=0.6)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t s")
    fig.suptitle(f"estimate minus {c.source}, +-3 sigma dashed")


def _plot_innovations(fig: Any, result: ReplayResult) -> None:
    axes = fig.subplots(4, 1, sharex=True)
    innov = [i for i in result.innovations if len(i.innovation) >= 3]
    t = np.array([i.t_s for i in innov])
    ok = np.array([i.position_accepted for i in innov], dtype=bool)
    vals = np.array([i.innovation[:3] for i in innov]) if innov else np.empty((0, 3))
    for j, label in enumerate(("north m", "east m", "down m")):
        ax = axes[j]
        if len(t):
            ax.plot(t[ok], vals[ok, j], "b.", ms=3, label="accepted")
            ax.plot(t[~ok], vals[~ok, j], "rx", ms=4, label="rejected")
        ax.set_ylabel(label, fontsize=8)
        ax.grid(True, alpha=0.3)
    nis = np.array([i.nis for i in innov])
    if len(t):
        axes[3].semilogy(t, np.where(np.isfinite(nis) & (nis > 0), nis, np.nan), "k.", ms=3)
    axes[3].set_ylabel("NIS", fontsize=8)
    axes[3].set_xlabel("t s")
    axes[0].legend(fontsize=7)
    fig.suptitle("GNSS position innovations (measured minus predicted)")


def write_report(folder: str | Path, data: LogData, result: ReplayResult,
                 comparison: Comparison | None, init_mode: str) -> dict[str, Any]:
    """Write track.png, differences.png, innovations.png, summary.md, summary.json."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    summary = build_summary(data, result, comparison, init_mode)
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    (folder / "summary.md").write_text(summary_markdown(summary))
    if len(result.estimates) == 0:
        return summary
    fig, ax = plt.subplots(figsize=(7, 6))
    _plot_track(ax, data, result, data.reference)
    fig.savefig(folder / "track.png", dpi=110)
    plt.close(fig)
    if comparison is not None and len(comparison):
        fig = plt.figure(figsize=(12, 8))
        _plot_differences(fig, comparison)
        fig.savefig(folder / "differences.png", dpi=100)
        plt.close(fig)
    fig = plt.figure(figsize=(9, 8))
    _plot_innovations(fig, result)
    fig.savefig(folder / "innovations.png", dpi=100)
    plt.close(fig)
    return summary
