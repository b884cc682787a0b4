"""Flight recorder costs: recording calls on the caller's thread, the writer thread, the disk.

The measurements (CPU times are per thread, so other processes on a shared machine inflate
them less than wall time would; still noisy):

* ``enqueue``: caller-thread CPU of one ``record_raw`` / ``record_event`` / sink append;
* ``flight``: a 200 Hz flight's record stream (per IMU sample: the raw RAW_IMU, the pipeline
  IMU event; per second also ATTITUDE 10, GPS_RAW_INT 5, TIMESYNC 1, VPE out 20, states 10,
  frame times 5 and one 640x480 JPEG at quality 85), as fast as it goes: caller and writer CPU
  per IMU sample, bytes per second of flight, MB per hour;
* ``throughput``: a burst of 4 KiB and 256 KiB records, wall MB/s to the disk including fsyncs;
* ``replay``: a short simulated flight recorded through the pipeline, replayed and checked bit
  for bit: CPU time and times real time;
* ``loopback`` (``--loopback S``): a recorded SITL loopback with camera and matcher, exact
  replay and raw-bytes replay compared with the recorded states.

    python tools/bench_recorder.py [--dir DIR] [--seconds 60] [--loopback 60] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.mavlink._pymavlink import mavlink
from companion.recorder.config import RecorderConfig
from companion.recorder.format import OVERHEAD, FrameJpeg, RawMavlink, RecordType
from companion.recorder.recorder import Recorder
from companion.replay.reader import RecordingReader
from companion.types import Frame, GnssFix, ImuSample, NavState

IMU_HZ = 200


def _cfg(directory: Path, **kw) -> RecorderConfig:
    base = dict(enabled=True, directory=str(directory), segment_mb=64.0, budget_mb=4096.0,
                min_free_mb=0.0, queue_size=2_000_000)
    return RecorderConfig(**{**base, **kw})


class _Null:
    def write(self, data: bytes) -> None:
        pass


def _mavlink_bytes() -> dict[str, bytes]:
    mav = mavlink.MAVLink(_Null(), srcSystem=1, srcComponent=1)
    msgs = {
        "RAW_IMU": mavlink.MAVLink_raw_imu_message(123456, 10, -20, -1000, 1, 2, 3, 0, 0, 0),
        "ATTITUDE": mavlink.MAVLink_attitude_message(1234, 0.01, -0.02, 1.5, 0.0, 0.0, 0.0),
        "GPS_RAW_INT": mavlink.MAVLink_gps_raw_int_message(
            123456789, 3, 470000000, 80000000, 500000, 120, 150, 2000, 9000, 12),
        "TIMESYNC": mavlink.MAVLink_timesync_message(0, 123456789),
        "VPE": mavlink.MAVLink_vision_position_estimate_message(
            123456789, 1.0, 2.0, -3.0, 0.0, 0.0, 1.5, [0.0] * 21, 0),
    }
    return {k: bytes(m.pack(mav)) for k, m in msgs.items()}


def _state(t_s: float) -> NavState:
    return NavState(t_s, 47.0, 8.0, 500.0, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3),
                    np.zeros(3), np.zeros(3), np.eye(15), {"filter": "ok", "gnss": "good"})


def bench_enqueue(directory: Path, n: int) -> dict[str, float]:
    """Caller-thread CPU of one call, µs."""
    rec = Recorder(_cfg(directory))
    rec.start()
    raw = _mavlink_bytes()["RAW_IMU"]
    sample = ImuSample(0.0, np.zeros(3), np.zeros(3), 0.005)
    fix = GnssFix(0.0, 47.0, 8.0, 500.0)
    sink = rec.event_sink()
    from companion.types import Event

    ev = Event("imu", sample)
    cases = {
        "record_raw (RAW_IMU bytes)": lambda: rec.record_raw(raw, 1.0, True),
        "record_event(imu)": lambda: rec.record_event(ev),
        "event_sink().append(imu)": lambda: sink.append(ev),
        "record_event(gnss)": lambda: rec.record_event(Event("gnss", fix)),
    }
    out = {}
    for name, call in cases.items():
        t0 = time.thread_time()
        for _ in range(n):
            call()
        out[name] = (time.thread_time() - t0) / n * 1e6
    state = _state(0.0)
    rec.record_state(state)
    t0 = time.thread_time()
    for k in range(n // 10):  # every call due: 1000 Hz rate, 10 Hz output spacing
        state.t_s = k * 0.1
        rec.record_state(state)
    out["record_state (due)"] = (time.thread_time() - t0) / (n // 10) * 1e6
    rec.stop(60.0)
    return out


def bench_flight(directory: Path, seconds: float) -> dict[str, float]:
    """The recorder's cost per IMU sample of a 200 Hz flight (see module docstring)."""
    rec = Recorder(_cfg(directory, frame_every_s=1.0, state_rate_hz=10.0))
    rec.start()
    raw = _mavlink_bytes()
    sink = rec.event_sink()
    from companion.types import Event

    rng = np.random.default_rng(0)
    image = (rng.random((480, 640, 3)) * 40 + np.linspace(0, 200, 640)[None, :, None]).astype(
        np.uint8)  # a gradient with noise: JPEG size of a real aerial frame's order
    n_imu = int(seconds * IMU_HZ)
    state = _state(0.0)
    caller_s = 0.0
    for k in range(n_imu):
        t_s = k / IMU_HZ
        imu = Event("imu", ImuSample(t_s, np.zeros(3), np.zeros(3), 1.0 / IMU_HZ))
        att = Event("attitude", (t_s, np.zeros(3)))
        gnss = Event("gnss", GnssFix(t_s, 47.0, 8.0, 500.0))
        state.t_s = t_s
        frame = Frame(t_s, image)
        if k % IMU_HZ == 0:  # a second apart in a real flight: let the last frame be encoded
            while rec._queue:
                time.sleep(0.001)
        t0 = time.thread_time()  # only the record_* calls are timed
        rec.record_raw(raw["RAW_IMU"], t_s, True)
        sink.append(imu)
        if k % 20 == 0:
            rec.record_raw(raw["ATTITUDE"], t_s, True)
            sink.append(att)
            rec.record_state(state)
        if k % 40 == 0:
            rec.record_raw(raw["GPS_RAW_INT"], t_s, True)
            sink.append(gnss)
            rec.record_frame(frame)
        if k % 10 == 0:
            rec.record_raw(raw["VPE"], t_s, False)
        if k % IMU_HZ == 0:
            rec.record_raw(raw["TIMESYNC"], t_s, False)
            rec.record_raw(raw["TIMESYNC"], t_s, True)
        caller_s += time.thread_time() - t0
    rec.stop(120.0)
    total = rec.counters["bytes"]
    by_type: dict[str, int] = {}
    for r in RecordingReader(rec.session_dir):
        size = len(r.payload.data) if isinstance(r.payload, RawMavlink) else 0
        if isinstance(r.payload, FrameJpeg):
            size = len(r.payload.jpeg)
        name = RecordType(r.type).name
        by_type[name] = by_type.get(name, 0) + size + OVERHEAD
    return {
        "imu_samples": n_imu,
        "caller_us_per_imu": caller_s / n_imu * 1e6,
        "writer_us_per_imu": rec.writer_cpu_s / n_imu * 1e6,
        "writer_cpu_pct_of_core_realtime": rec.writer_cpu_s / seconds * 100.0,
        "bytes_per_s_of_flight": total / seconds,
        "mb_per_hour": total / seconds * 3600 / 1e6,
        "dropped": rec.counters["dropped"],
        "frames_skipped_busy": rec.counters["frames_skipped_busy"],
        "mb_per_hour_without_images": (total - by_type.get("FRAME_JPEG", 0)) / seconds
        * 3600 / 1e6,
    }


def bench_throughput(directory: Path, record_kib: int, total_mb: float) -> dict[str, float]:
    rec = Recorder(_cfg(directory, segment_mb=64.0, flush_s=1.0))
    rec.start()
    blob = os.urandom(record_kib * 1024)
    n = int(total_mb * 1024 // record_kib)
    wall0 = time.perf_counter()
    for k in range(n):
        rec.record_raw(blob, k * 1e-3, True)
        while len(rec._queue) > 2000:  # bounded memory: wait for the writer
            time.sleep(0.0005)
    rec.stop(120.0)
    wall = time.perf_counter() - wall0
    mb = rec.counters["bytes"] / 1e6
    return {"record_kib": record_kib, "mb": mb, "wall_s": wall, "mb_per_s": mb / wall,
            "writer_cpu_s": rec.writer_cpu_s, "dropped": rec.counters["dropped"]}


def bench_replay(directory: Path) -> dict[str, float]:
    """Record a short simulated flight through the pipeline, then replay it exactly."""
    from companion.core.initializer import InitConfig
    from companion.core.pipeline import Pipeline, PipelineOptions
    from companion.nav.params import NavParams
    from companion.recorder.meta import pipeline_meta
    from companion.replay.recording import check_replay
    from companion.sim import sensors
    from companion.sim.run import Scenario, epochs, simulate
    from companion.sim.trajectory import generate, turn_flight

    params = NavParams()
    flight = turn_flight()
    traj = generate(flight, float(IMU_HZ))
    data = simulate(Scenario(flight=flight, imu_rate_hz=float(IMU_HZ), gnss=sensors.GnssConfig
                             .from_params(params, report_sigmas=True), optical=None),
                    params, np.random.default_rng(3), traj)
    rec = Recorder(_cfg(directory))
    pipe = Pipeline(params, InitConfig(), PipelineOptions(record=True), events=rec.event_sink())
    rec.start(pipeline_meta(pipe))
    for k, (imu, items) in enumerate(epochs(data)):
        if k % 20 == 0:
            pipe.attitude(imu.t_s, traj.euler_rad[k])
        pipe.imu(imu)
        for item in items:
            pipe.gnss(item)
        if k % 10 == 0 and (state := pipe.state()) is not None:
            rec.record_state(state)
    rec.stop(60.0)
    span_s = float(traj.t_s[-1] - traj.t_s[0])
    t0 = time.process_time()
    check = check_replay(rec.session_dir)
    cpu_s = time.process_time() - t0
    t0 = time.process_time()
    n = sum(1 for _ in RecordingReader(rec.session_dir))
    read_s = time.process_time() - t0
    return {"flight_s": span_s, "states": check.states, "exact": check.exact,
            "replay_cpu_s": cpu_s, "x_realtime": span_s / cpu_s,
            "records": n, "read_records_per_s": n / read_s}


def bench_loopback(directory: Path, duration_s: float, speedup: float) -> dict[str, float]:
    """A SITL loopback with the camera (real matcher, vision worker thread) recorded by the
    service's own recorder; then the exact and the raw replay against the recorded states."""
    import asyncio
    from dataclasses import replace

    from companion.loopback.autopilot import ScaledClock, SimAutopilot
    from companion.loopback.scoring import Truth
    from companion.nav.params import NavParams
    from companion.recorder.format import same_state
    from companion.replay.recording import (
        check_replay,
        horizontal_diff_m,
        recorded_states,
        replay_raw,
    )
    from companion.service.camera import ScheduledFrameSource
    from companion.service.service import Service
    from companion.sim import loopback as lb

    plan = lb.LoopbackPlan(duration_s=duration_s, speedup=speedup, denied=False, spoof=False)
    data = lb.sensor_data(plan, NavParams())
    truth = Truth(data.traj, plan.duration_s)
    clock = ScaledClock(plan.speedup)
    camera = lb.SimCamera(truth, plan.camera_fps, plan.seed, clock)  # forks: before threads

    async def fly() -> Service:
        port = lb.free_udp_port()
        cfg = replace(lb.service_config(plan, port),
                      recorder=_cfg(directory, frame_every_s=1.0, state_rate_hz=10.0))
        service = Service(cfg, clock=clock, frame_source=ScheduledFrameSource(camera, clock))
        task = asyncio.create_task(service.run())
        await asyncio.sleep(0.2)
        autopilot = SimAutopilot(lb.FreshGnssSource(data, truth.end_s), plan.dialect,
                                 f"udpout:127.0.0.1:{port}", clock)
        t0_s = clock.now() - autopilot.time_boot_s()
        camera.start_at(t0_s)
        autopilot.start()
        try:
            while clock.now() - t0_s < truth.end_s + 0.5 and not task.done():
                await asyncio.sleep(0.25)
        finally:
            service.request_stop()
            await task
            autopilot.stop()
            camera.close()
        return service

    service = asyncio.run(fly())
    rec = service.recorder
    check = check_replay(rec.session_dir)
    recorded = recorded_states(rec.session_dir)
    raw = replay_raw(rec.session_dir)
    by_t = {s.t_s: s for s in raw}
    diffs, same = [], 0
    for s in recorded:
        r = by_t.get(s.t_s)
        if r is None:
            continue
        same += same_state(s, r)
        diffs.append(horizontal_diff_m(r, s))
    p = service.pipeline
    return {"flight_s": duration_s, "states": check.states, "exact": check.exact,
            "vision_accepted": p.counters["vision_accepted"],
            "raw_states": len(diffs), "raw_identical": same,
            "raw_max_diff_m": float(max(diffs)) if diffs else float("nan"),
            "raw_rms_diff_m": float(np.sqrt(np.mean(np.square(diffs)))) if diffs else float(
                "nan"),
            "mb": rec.counters["bytes"] / 1e6, "dropped": rec.counters["dropped"],
            "writer_cpu_s": rec.writer_cpu_s, "link_queue_drops":
            service.link.counters["queue_drops"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", help="folder on the disk to measure (default: a temporary one)")
    ap.add_argument("--seconds", type=float, default=60.0, help="flight length simulated")
    ap.add_argument("--calls", type=int, default=200_000, help="calls per enqueue case")
    ap.add_argument("--mb", type=float, default=256.0, help="MB per throughput case")
    ap.add_argument("--loopback", type=float, default=0.0, metavar="S",
                    help="also a recorded S-second SITL loopback with camera (0 = skip)")
    ap.add_argument("--speedup", type=float, default=4.0, help="loopback speedup")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    root = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="bench_recorder_"))
    results: dict[str, object] = {}
    try:
        results["enqueue_us"] = bench_enqueue(root / "enqueue", args.calls)
        results["flight"] = bench_flight(root / "flight", args.seconds)
        results["throughput"] = [bench_throughput(root / f"tp{k}", k, args.mb) for k in (4, 256)]
        results["replay"] = bench_replay(root / "replay")
        if args.loopback > 0:
            results["loopback"] = bench_loopback(root / "loopback", args.loopback, args.speedup)
    finally:
        if not args.dir:
            shutil.rmtree(root, ignore_errors=True)
    print(f"recorder benchmark ({os.cpu_count()} cores, shared machine: timings are noisy)")
    print("\nenqueue, caller-thread CPU per call")
    for name, us in results["enqueue_us"].items():
        print(f"  {name:32s} {us:7.2f} us")
    f = results["flight"]
    print(f"\nflight mix, {args.seconds:.0f} s at {IMU_HZ} Hz IMU ({f['imu_samples']} samples)")
    for key in ("caller_us_per_imu", "writer_us_per_imu", "writer_cpu_pct_of_core_realtime",
                "bytes_per_s_of_flight", "mb_per_hour", "mb_per_hour_without_images", "dropped",
                "frames_skipped_busy"):
        print(f"  {key:32s} {f[key]:12.2f}")
    print("\nthroughput (writer thread, fsync every 1 s)")
    print(f"  {'record':>8s} {'MB':>8s} {'wall s':>8s} {'MB/s':>8s} {'writer CPU s':>13s}")
    for t in results["throughput"]:
        print(f"  {t['record_kib']:>6d}KiB {t['mb']:8.1f} {t['wall_s']:8.2f} {t['mb_per_s']:8.1f}"
              f" {t['writer_cpu_s']:13.2f}")
    r = results["replay"]
    print(f"\nexact replay of a {r['flight_s']:.0f} s {IMU_HZ} Hz flight: {r['states']} states, "
          f"exact={r['exact']}, {r['replay_cpu_s']:.2f} s CPU = {r['x_realtime']:.0f}x real time;"
          f" reading alone {r['read_records_per_s']:.0f} records/s")
    if "loopback" in results:
        lo = results["loopback"]
        print(f"\nrecorded SITL loopback with camera, {lo['flight_s']:.0f} s: {lo['states']} "
              f"states, {lo['vision_accepted']} vision fixes accepted, exact={lo['exact']}; "
              f"{lo['mb']:.1f} MB, writer CPU {lo['writer_cpu_s']:.2f} s, dropped "
              f"{lo['dropped']}, link queue drops {lo['link_queue_drops']}")
        print(f"  raw-bytes replay: {lo['raw_identical']}/{lo['raw_states']} states identical, "
              f"horizontal difference max {lo['raw_max_diff_m']:.3g} m, "
              f"rms {lo['raw_rms_diff_m']:.3g} m")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
