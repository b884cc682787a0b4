"""Replay every log in a folder and measure the estimate against each log's own GNSS.

usage: bench_logs.py DIR [--json PATH] [--timeout-s S] [--init auto|gnss|static]

Every DataFlash, ULog and tlog file under DIR (recursively) goes through ``companion replay``'s
own steps (``read_log``, ``choose_init``, ``start_problem``, ``run_replay``) in a child process
with a per-log timeout, so a log that raises or hangs becomes a row saying so instead of ending
the bench. Per log: vehicle (the log's own name for it), IMU and GNSS rates, span, estimates,
GNSS accepted %, spoofing claims, times GNSS was followed after an inconsistency (INS
re-aligned), resets, median / p95 / max horizontal distance from the
estimate to the log's 3-D fixes, mean NIS of the accepted fixes, and the replay's status. The
distance is to every fix the log holds but those the filter de-weighted because the barometer
showed their height off (counted in "baro de-weighted": a glitch, ``evidence.BaroWitness``); a
shorter glitch that is correctly rejected shows as a large max with a small median, which is why
the median and p95 are given too.
``--json`` writes the rows and the totals with the same keys as the table.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.initializer import InitConfig
from companion.logs import LogError, detect_format, find_logs, read_log
from companion.logs.model import LogData, Reference
from companion.replay.compare import compare
from companion.replay.runner import ReplayResult, choose_init, run_replay, start_problem

COLUMNS = (  # (key, heading, format)
    ("log", "log", "{}"), ("vehicle", "vehicle", "{}"), ("imu_hz", "IMU Hz", "{:.0f}"),
    ("gnss_hz", "GNSS Hz", "{:.1f}"), ("span_s", "span s", "{:.0f}"),
    ("estimates", "estimates", "{}"), ("gnss_accepted_pct", "GNSS accepted %", "{:.1f}"),
    ("spoof_claims", "spoofing claims", "{}"),
    ("gnss_followed", "GNSS followed (inconsistent)", "{}"),
    ("gnss_deweighted", "baro de-weighted", "{}"), ("resets", "resets", "{}"),
    ("dist_median_m", "median m", "{:.2f}"), ("dist_p95_m", "p95 m", "{:.2f}"),
    ("dist_max_m", "max m", "{:.1f}"), ("nis_mean", "NIS mean", "{:.2f}"),
    ("status", "status", "{}"))


def vehicle_of(path: Path, fmt: str) -> str:
    """The log's own name for the vehicle and firmware (DataFlash's first MSG, ULog's sys_name
    and ver_sw_release), or '-'."""
    try:
        if fmt == "dataflash":
            from pymavlink import DFReader

            msg = DFReader.DFReader_binary(str(path), zero_time_base=True).recv_match(type="MSG")
            return str(msg.Message).strip() if msg is not None else "-"
        if fmt == "ulog":
            from pyulog import ULog

            info = ULog(str(path), message_name_filter_list=[]).msg_info_dict
            return " ".join(str(info[k]) for k in ("sys_name", "ver_hw") if k in info) or "-"
    except Exception:  # a name is decoration; the replay reports real problems
        return "-"
    return "-"


def gnss_reference(data: LogData, leave_out_s: frozenset[float] = frozenset()) -> Reference:
    """The log's 3-D fixes as a reference trajectory (position only), but those at
    ``leave_out_s``."""
    fixes = [f for f in data.gnss if f.fix_type >= 3 and math.isfinite(f.lat_deg)
             and math.isfinite(f.lon_deg) and f.t_s not in leave_out_s]
    n = len(fixes)
    return Reference("log GNSS", np.array([f.t_s for f in fixes]),
                     np.array([f.lat_deg for f in fixes]), np.array([f.lon_deg for f in fixes]),
                     np.array([f.height_m for f in fixes]), np.full((n, 3), np.nan),
                     np.full((n, 3), np.nan))


def rate_hz(times_s: list[float]) -> float:
    """Median sample rate of a stream (NaN with fewer than two samples)."""
    dt = np.diff(np.asarray(times_s, dtype=float))
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if len(dt) else math.nan


def measure(data: LogData, result: ReplayResult) -> dict[str, Any]:
    """The row's figures from a finished replay."""
    innov = result.innovations
    nis = [i.nis for i in innov if i.accepted and math.isfinite(i.nis)]
    deweighted = frozenset(i.t_s for i in innov if i.deweighted)
    c = compare(result.estimates, gnss_reference(data, deweighted))
    dist = np.hypot(c.d_ned_m[:, 0], c.d_ned_m[:, 1]) if len(c) else np.empty(0)
    dist = dist[np.isfinite(dist)]

    def pct(q: float) -> float:
        return float(np.percentile(dist, q)) if len(dist) else math.nan

    return {
        "estimates": len(result.estimates),
        "gnss_accepted_pct": 100.0 * sum(i.accepted for i in innov) / len(innov)
        if innov else math.nan,
        "spoof_claims": int(result.counters.get("gnss_spoof_suspected", 0)),
        "gnss_followed": int(result.counters.get("gnss_followed_inconsistent", 0)),
        "gnss_deweighted": len(deweighted),
        "resets": sum(v for k, v in result.counters.items() if k.startswith("reset_")),
        "dist_median_m": pct(50), "dist_p95_m": pct(95), "dist_max_m": pct(100),
        "nis_mean": float(np.mean(nis)) if nis else math.nan,
        "status": result.status,
    }


COUNTS = ("estimates", "spoof_claims", "gnss_followed", "gnss_deweighted", "resets")


def empty_row(path: Path) -> dict[str, Any]:
    """A row for a log with nothing measured yet: counts 0, figures NaN."""
    row: dict[str, Any] = {key: math.nan for key, _, _ in COLUMNS}
    row.update({key: 0 for key in COUNTS}, log=path.name, vehicle="-", status="")
    return row


def bench_one(path: Path, init_mode: str) -> dict[str, Any]:
    """One log's row; a log that cannot be read or started says why in ``status``."""
    row = empty_row(path)
    try:
        fmt = detect_format(path)
        row["vehicle"] = vehicle_of(path, fmt)
        data = read_log(path, fmt)
    except LogError as exc:
        row["status"] = f"refused: {exc}"
        return row
    row.update(imu_hz=rate_hz([s.t_s for s in data.imu]),
               gnss_hz=rate_hz([f.t_s for f in data.gnss]), span_s=data.duration_s)
    cfg = choose_init(data, InitConfig(mode=init_mode))
    problem = start_problem(data, cfg)
    if problem:
        row["status"] = f"refused: {problem}"
        return row
    result = run_replay(data, init_cfg=cfg)
    row.update(measure(data, result))
    return row


def _child(path: Path, init_mode: str, out: Any) -> None:
    try:
        out.put(bench_one(path, init_mode))
    except Exception as exc:  # reported as the log's row, not raised
        last = traceback.extract_tb(exc.__traceback__)[-1]
        out.put({"status": f"raised {type(exc).__name__}: {exc} "
                           f"({Path(last.filename).name}:{last.lineno})"})


def bench_log(path: Path, init_mode: str = "auto", timeout_s: float = 600.0) -> dict[str, Any]:
    """``bench_one`` in a child process: a raise or a hang becomes the row's status."""
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    proc = ctx.Process(target=_child, args=(path, init_mode, out), daemon=True)
    proc.start()
    try:
        row = out.get(timeout=timeout_s)
    except Exception:  # queue.Empty: the child hung or died without a row
        row = {"status": f"timeout: no result in {timeout_s:g} s" if proc.is_alive()
               else f"died: exit code {proc.exitcode}"}
    proc.kill()
    proc.join()
    return {**empty_row(path), **row, "path": str(path)}


def totals(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Over the logs: counts, claims and resets summed, the worst distances."""
    ran = [r for r in rows if r["estimates"]]

    def worst(key: str) -> float:
        return max((r[key] for r in ran if math.isfinite(r[key])), default=math.nan)

    return {"log": f"{len(rows)} logs", "vehicle": f"{len(ran)} navigated",
            "imu_hz": math.nan, "gnss_hz": math.nan,
            "span_s": sum(r["span_s"] for r in rows if math.isfinite(r["span_s"])),
            **{key: sum(r[key] for r in rows) for key in COUNTS},
            "gnss_accepted_pct": math.nan,
            "dist_median_m": worst("dist_median_m"), "dist_p95_m": worst("dist_p95_m"),
            "dist_max_m": worst("dist_max_m"), "nis_mean": math.nan,
            "status": f"{sum(r['status'].startswith(('raised', 'timeout', 'died')) for r in rows)}"
                      " raised or hung"}


def _cell(value: Any, fmt: str) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return "-"
    return fmt.format(value).replace("|", "/")


def table(rows: list[dict[str, Any]], total: dict[str, Any]) -> str:
    """Markdown table, one row per log, then the totals (worst distances)."""
    lines = ["| " + " | ".join(h for _, h, _ in COLUMNS) + " |",
             "|" + "---|" * len(COLUMNS)]
    for r in [*rows, total]:
        lines.append("| " + " | ".join(_cell(r[k], f) for k, _, f in COLUMNS) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--json", type=Path, help="write rows and totals here")
    ap.add_argument("--timeout-s", type=float, default=600.0, help="per log")
    ap.add_argument("--init", default="auto", choices=("auto", "gnss", "static"))
    args = ap.parse_args(argv)
    if not args.folder.is_dir():
        print(f"bench_logs: {args.folder}: not a folder", file=sys.stderr)
        return 2
    rows = []
    for path in find_logs([args.folder]):
        rows.append(bench_log(path, args.init, args.timeout_s))
        print(f"bench_logs: {path.name}: {rows[-1]['status']}", file=sys.stderr)
    total = totals(rows)
    print(table(rows, total))
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows, "totals": total}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
