"""The paper's experiment as a Monte Carlo: GNSS alone vs GNSS + INS + optical heading.

Each run flies companion.sim.trajectory.paper_flight with Table 1 sensor errors (the simulator
and the filter share NavParams and its PSD convention), starts the filter from an error drawn
from its own P0, and scores it against truth after a convergence period (--skip-s). Printed:
the paper's figures, the GNSS receiver alone, the integrated solution, the filter's own 1-sigma
and the steady-state Riccati bound (companion.sim.riccati), which shows where a paper figure is
out of reach under the paper's own assumptions (white Table 1 errors at the chosen GNSS rate).

    python tools/bench_paper.py [--runs N] [--json PATH] [--plot PATH] [--seed S]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np
import scipy.stats

from companion.nav.params import NavParams
from companion.sim import riccati, sensors
from companion.sim.run import RunResult, Scenario, run
from companion.sim.trajectory import Trajectory, generate, paper_flight

ARCMIN_PER_RAD = 180.0 * 60.0 / math.pi
PAPER = {"lat_m": 0.2, "lon_m": 0.15, "alt_m": 0.6, "vel_rms_mps": 0.0086, "att_arcmin": 30.0}
PAPER_GNSS = {"lat_m": 5.0, "lon_m": 6.0, "alt_m": 10.0, "vel_rms_mps": 0.05, "att_arcmin": None}
KEYS = ("lat_m", "lon_m", "alt_m", "vel_rms_mps", "att_arcmin")

_TRAJ: Trajectory | None = None
_SCENARIO: Scenario | None = None


def _init_worker(scenario: Scenario) -> None:
    global _TRAJ, _SCENARIO
    _SCENARIO = scenario
    _TRAJ = generate(scenario.flight, scenario.imu_rate_hz)


def _one(job: tuple[int, NavParams]) -> RunResult:
    assert _SCENARIO is not None
    seed, params = job
    return run(_SCENARIO, params, seed=seed, traj=_TRAJ)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def summarise(results: list[RunResult], skip_s: float) -> dict:
    """RMS over runs and epochs after ``skip_s``; velocity is the per-axis RMS of 3 axes,
    attitude the RMS of the total error angle (and per axis N/E/D in ``att_axes_arcmin``)."""
    keep = [r.t_s >= r.t_s[0] + skip_s for r in results]
    err = np.concatenate([r.err[m] for r, m in zip(results, keep, strict=True)])
    sig = np.concatenate([r.sigma[m] for r, m in zip(results, keep, strict=True)])
    gp = np.concatenate([r.gnss_pos_err_ned_m for r in results])
    gv = np.concatenate([r.gnss_vel_err_ned_mps for r in results])
    att = np.linalg.norm(err[:, 6:9], axis=1) * ARCMIN_PER_RAD
    integrated = {"lat_m": _rms(err[:, 0]), "lon_m": _rms(err[:, 1]), "alt_m": _rms(err[:, 2]),
                  "vel_rms_mps": _rms(err[:, 3:6]), "att_arcmin": _rms(att),
                  "att_axes_arcmin": [_rms(err[:, i]) * ARCMIN_PER_RAD for i in (6, 7, 8)]}
    sigma = {"lat_m": _rms(sig[:, 0]), "lon_m": _rms(sig[:, 1]), "alt_m": _rms(sig[:, 2]),
             "vel_rms_mps": _rms(sig[:, 3:6]),
             "att_arcmin": math.sqrt(np.mean(np.sum(sig[:, 6:9] ** 2, axis=1))) * ARCMIN_PER_RAD,
             "att_axes_arcmin": [_rms(sig[:, i]) * ARCMIN_PER_RAD for i in (6, 7, 8)]}
    gnss = {"lat_m": _rms(gp[:, 0]), "lon_m": _rms(gp[:, 1]), "alt_m": _rms(gp[:, 2]),
            "vel_rms_mps": _rms(gv), "att_arcmin": None}
    # NEES: at each epoch the mean over N runs, against chi2(N*dof)/N (Bar-Shalom 2001, 5.4.2)
    n = len(results)
    n_ep = min(int(m.sum()) for m in keep)
    out = {"gnss_only": gnss, "integrated": integrated, "sigma": sigma}
    for key, dof, attr in (("", 15, "nees"), ("_pva", 9, "nees_pva")):
        per_epoch = np.mean([getattr(r, attr)[m][:n_ep] for r, m in zip(results, keep,
                                                                          strict=True)], axis=0)
        lo, hi = (float(scipy.stats.chi2.ppf(p, n * dof) / n) for p in (0.025, 0.975))
        out[f"nees{key}_mean"] = float(np.mean(per_epoch))
        out[f"nees{key}_bounds"] = [lo, hi]
        out[f"nees{key}_in_bounds_frac"] = float(np.mean((per_epoch >= lo) & (per_epoch <= hi)))
        out[f"nees{key}_dof"] = dof
    nis = {}
    for kind in ("gnss", "heading", "vision", "baro"):
        vals = [(v, d) for r in results for v, d, a in zip(r.updates[kind].nis,
                r.updates[kind].dof, r.updates[kind].accepted, strict=True) if a]
        if vals:
            v, d = np.array(vals).T
            nis[kind] = {"mean": float(v.mean()), "dof_mean": float(d.mean()), "n": len(v),
                         "rejected": sum(not a for r in results for a in r.updates[kind].accepted)}
    out["nis"] = nis
    # clean data: any spoofing flag is a false alarm of the integrity monitor
    status = [np.array(r.integrity_status) for r in results]
    out["integrity_clean"] = {
        "runs_flagged": int(sum((st == "spoof_suspected").any() for st in status)),
        "epochs": int(sum(len(st) for st in status)),
        "epochs_not_good": int(sum((st != "good").sum() for st in status)),
    }
    return out


def plot(result: RunResult, path: str, skip_s: float) -> None:
    """Error vs time with +-3 sigma, as the paper's figures 5-10 (position N/E/D, attitude);
    the y range fits the converged part (after ``skip_s``), the start-up transient is clipped."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 3, figsize=(15, 9), sharex=True)
    panels = [(0, "north position error, m", 1.0), (1, "east position error, m", 1.0),
              (2, "down position error, m", 1.0), (3, "north velocity error, m/s", 1.0),
              (4, "east velocity error, m/s", 1.0), (5, "down velocity error, m/s", 1.0),
              (6, "attitude error about N, arcmin", ARCMIN_PER_RAD),
              (7, "attitude error about E, arcmin", ARCMIN_PER_RAD),
              (8, "attitude error about D (heading), arcmin", ARCMIN_PER_RAD)]
    for ax, (i, title, scale) in zip(axes.T.ravel(), panels, strict=True):
        ax.plot(result.t_s, result.err[:, i] * scale, lw=0.7, label="error (true - estimate)")
        ax.plot(result.t_s, 3 * result.sigma[:, i] * scale, "r--", lw=0.7, label="±3σ")
        ax.plot(result.t_s, -3 * result.sigma[:, i] * scale, "r--", lw=0.7)
        steady = result.t_s >= result.t_s[0] + skip_s
        top = 1.5 * max(3 * result.sigma[steady, i].max(), np.abs(result.err[steady, i]).max())
        ax.set_ylim(-top * scale, top * scale)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time, s")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Integrated INS/GNSS/optical-heading errors, one Monte Carlo run")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--plot", metavar="PATH")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--imu-hz", type=float, default=100.0)
    ap.add_argument("--gnss-hz", type=float, default=10.0)
    ap.add_argument("--optical-hz", type=float, default=1.0)
    ap.add_argument("--legs", type=int, default=4, help="straight legs of the paper-like flight")
    ap.add_argument("--leg-s", type=float, default=40.0, help="length of each straight leg")
    ap.add_argument("--skip-s", type=float, default=60.0, help="convergence time not scored")
    ap.add_argument("--cov-interval-s", type=float, default=None,
                    help="override NavParams.cov_interval_s (0: P propagated every IMU sample)")
    a = ap.parse_args(argv)
    if a.runs < 1:
        ap.error("--runs must be >= 1")

    params = NavParams() if a.cov_interval_s is None else NavParams(
        cov_interval_s=a.cov_interval_s)
    scenario = Scenario(
        flight=paper_flight(legs=a.legs, leg_s=a.leg_s), imu_rate_hz=a.imu_hz,
        gnss=replace(sensors.GnssConfig.from_params(params), rate_hz=a.gnss_hz),
        optical=replace(sensors.OpticalConfig.from_params(params), rate_hz=a.optical_hz),
        record_hz=min(a.gnss_hz, 10.0))
    jobs = [(a.seed + i, params) for i in range(a.runs)]
    t0 = time.perf_counter()
    if a.workers > 1:
        with ProcessPoolExecutor(a.workers, initializer=_init_worker,
                                 initargs=(scenario,)) as ex:
            results = list(ex.map(_one, jobs))
    else:
        _init_worker(scenario)
        results = [_one(j) for j in jobs]
    wall_s = time.perf_counter() - t0

    out = {"paper": PAPER, "paper_gnss": PAPER_GNSS, **summarise(results, a.skip_s)}
    ss = riccati.steady_state(params, a.gnss_hz, a.optical_hz)
    out["riccati"] = {"lat_m": float(ss.pos_sigma_ned_m[0]), "lon_m": float(ss.pos_sigma_ned_m[1]),
                      "alt_m": float(ss.pos_sigma_ned_m[2]), "vel_rms_mps": ss.vel_sigma_mps,
                      "att_arcmin": ss.att_sigma_rad * ARCMIN_PER_RAD}
    # the GNSS rate at which each paper figure would be the steady-state sigma: the paper's
    # figures need very different rates, so no single white-noise set-up reaches them all
    names = {"lat_m": "lat_m", "lon_m": "lon_m", "alt_m": "alt_m", "vel_rms_mps": "vel_mps",
             "att_arcmin": "att_rad"}
    out["riccati_gnss_hz_for_paper"] = {
        k: riccati.rate_for_sigma(params, names[k], PAPER[k] / (ARCMIN_PER_RAD if k ==
                                  "att_arcmin" else 1.0), a.optical_hz) for k in KEYS}
    out["runs"] = a.runs
    out["config"] = {"imu_hz": a.imu_hz, "gnss_hz": a.gnss_hz, "optical_hz": a.optical_hz,
                     "cov_interval_s": params.cov_interval_s,
                     "discretization": params.discretization,
                     "flight_s": float(results[0].t_s[-1]), "skip_s": a.skip_s,
                     "seed": a.seed, "wall_s": wall_s, "workers": a.workers}
    g, i = out["gnss_only"], out["integrated"]
    out["targets"] = {
        "pos_quarter_of_gnss": all(i[k] <= 0.25 * g[k] for k in ("lat_m", "lon_m", "alt_m")),
        "vel_third_of_gnss_noise": i["vel_rms_mps"] <= math.sqrt(params.gnss_vel_var_m2ps2) / 3,
        "nees_in_bounds": out["nees_bounds"][0] <= out["nees_mean"] <= out["nees_bounds"][1],
    }

    cols = ("paper", "paper_gnss", "gnss_only", "integrated", "sigma", "riccati")
    print(f"{a.runs} runs x {out['config']['flight_s']:.0f} s, IMU {a.imu_hz:g} Hz (P every "
          f"{params.cov_interval_s:g} s, {params.discretization}), GNSS "
          f"{a.gnss_hz:g} Hz, optical heading {a.optical_hz:g} Hz; scored after {a.skip_s:g} s; "
          f"wall {wall_s:.1f} s on {a.workers} worker(s) (shared machine: noisy)")
    print(f"{'quantity (RMS)':<16}" + "".join(f"{c:>14}" for c in cols))
    for k in KEYS:
        cells = [out[c][k] for c in cols]
        print(f"{k:<16}" + "".join(f"{'-':>14}" if v is None else f"{v:>14.4g}" for v in cells))
    for key in ("nees", "nees_pva"):
        lo, hi = out[f"{key}_bounds"]
        frac = out[f"{key}_in_bounds_frac"]
        print(f"{key} mean {out[f'{key}_mean']:.3f} (dof {out[f'{key}_dof']}), 95% bounds for the "
              f"{a.runs}-run mean [{lo:.3f}, {hi:.3f}], epochs inside {frac:.1%}")
    for kind, v in out["nis"].items():
        print(f"NIS {kind}: mean {v['mean']:.3f} (dof {v['dof_mean']:.2f}), n {v['n']}, "
              f"rejected {v['rejected']}")
    rates = out["riccati_gnss_hz_for_paper"]
    print("GNSS rate at which the Riccati sigma equals the paper's figure: " + ", ".join(
        f"{k} {'not crossed in 0.05-1000 Hz' if v is None else f'{v:.3g} Hz'}"
        for k, v in rates.items()))
    ic = out["integrity_clean"]
    print(f"integrity on clean data: {ic['runs_flagged']} of {a.runs} runs flagged spoofing, "
          f"{ic['epochs_not_good']} of {ic['epochs']} GNSS epochs not 'good'")
    verdicts = (f"{k}={'PASS' if v else 'FAIL'}" for k, v in out["targets"].items())
    print("targets:", ", ".join(verdicts))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=2)
    if a.plot:
        plot(results[0], a.plot, a.skip_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
