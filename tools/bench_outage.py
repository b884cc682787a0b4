"""Dead reckoning on real logs: GNSS withheld for CUT seconds from the middle of each log.

For every log given (files, or folders searched recursively for .bin/.ulg/.tlog) whose GNSS
spans at least CUT + 2 MARGIN seconds, the GNSS fixes in the CUT seconds centred on the middle
of the GNSS span are withheld (``companion.replay.outage``, as ``companion replay --gnss-outage``
does) and the estimate at the end of the cut is compared with the withheld fix there. Prints a
table: horizontal error, stated horizontal 1-sigma, whether the error is inside 3 sigma, and the
mean GNSS NIS of the replay; ``--json PATH`` writes the same rows.

    python tools/bench_outage.py ../shared/data/reallogs/ardupilot --cut-s 30
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from companion.core.initializer import InitConfig
from companion.logs import LogError, find_logs, read_log
from companion.nav.params import NavParams
from companion.replay.outage import Outage, cut_gnss, outage_results
from companion.replay.runner import choose_init, run_replay


def bench_one(path: Path, cut_s: float, margin_s: float, params: NavParams) -> dict[str, object]:
    row: dict[str, object] = {"log": path.name}
    try:
        data = read_log(path, "auto")
    except (LogError, OSError) as exc:
        return {**row, "skipped": f"unreadable: {exc}"}
    if len(data.gnss) < 2 or data.gnss[-1].t_s - data.gnss[0].t_s < cut_s + 2 * margin_s:
        return {**row, "skipped": "GNSS span too short"}
    mid = 0.5 * (data.gnss[0].t_s + data.gnss[-1].t_s)
    outages = [Outage(mid - 0.5 * cut_s, mid + 0.5 * cut_s)]
    data.gnss, withheld = cut_gnss(data.gnss, outages)
    result = run_replay(data, params, choose_init(data, InitConfig()))
    nis = [i.nis / max(len(i.innovation), 1) for i in result.innovations
           if i.accepted and math.isfinite(i.nis)]
    [res] = outage_results(result.estimates, outages, withheld)
    return {**row, **res.as_dict(), "status": result.status,
            "gnss_nis_per_dof": float(np.mean(nis)) if nis else math.nan,
            "imu_hz": (len(data.imu) - 1) / data.duration_s if data.duration_s > 0 else math.nan}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", type=Path, nargs="+")
    ap.add_argument("--cut-s", type=float, default=30.0)
    ap.add_argument("--margin-s", type=float, default=15.0,
                    help="GNSS needed on either side of the cut (s)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    rows = [bench_one(p, args.cut_s, args.margin_s, NavParams()) for p in find_logs(args.paths)]
    print(f"{'log':45s} {'IMU Hz':>6s} {'cut s':>13s} {'err m':>8s} {'1-sig m':>8s} "
          f"{'in 3sig':>7s} {'NIS/dof':>7s}")
    for r in rows:
        if "skipped" in r:
            print(f"{r['log']:45s} skipped: {r['skipped']}")
            continue
        print(f"{r['log']:45s} {r['imu_hz']:6.1f} {r['start_s']:6.1f}-{r['end_s']:6.1f} "
              f"{r['error_h_m']:8.2f} {r['sigma_h_m']:8.2f} {r['within_3sigma']!s:>7s} "
              f"{r['gnss_nis_per_dof']:7.2f}")
    done = [r for r in rows if "skipped" not in r]
    if done:
        within10 = sum(r["error_h_m"] <= 10.0 for r in done)
        within3s = sum(bool(r["within_3sigma"]) for r in done)
        print(f"within 10 m: {within10}/{len(done)}; within 3 stated sigma: {within3s}/{len(done)}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
