"""Damaged files at ``companion replay``: each case is one seed file with one seeded mutation,
replayed by the command's own entry point in a worker process.

Seeds: a recording segment of a short loopback flight, made here by the product itself, and the
head of each file given with ``--seed-file`` (by default the shared DataFlash, ULog and tlog
samples, where ``../shared`` exists). An exit code
is a clean outcome (0 replayed, 1 refused, 3 could not start); an exception out of ``main`` is
an escape; a case still running after ``timeout_s`` is a hang (SIGALRM in the worker).
"""

from __future__ import annotations

import contextlib
import io
import logging
import multiprocessing
import os
import random
import signal
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from companion.loopback.flight import LoopbackPlan, fly_loopback
from companion.recorder.format import SEGMENT_SUFFIX
from fuzzing.tally import Tally

SHARED_SEEDS = (  # where ../shared exists: one per reader, cut to MAX_SEED_BYTES
    "../shared/data/logs/ardupilot_plane_test.BIN",
    "../shared/data/logs/px4_sample_log_small.ulg",
    "../shared/data/reallogs/tlog/uavlogviewer_flight_logs.tlog",
)
MAX_SEED_BYTES = 128 * 1024


def _flip(rnd: random.Random, b: bytearray) -> None:
    for _ in range(rnd.randint(1, 8)):
        i = rnd.randrange(len(b))
        b[i] ^= 1 << rnd.randrange(8)


def _bytes(rnd: random.Random, b: bytearray) -> None:
    i = rnd.randrange(len(b))
    b[i:i + rnd.randint(1, 16)] = rnd.randbytes(rnd.randint(1, 16))


def _zero_block(rnd: random.Random, b: bytearray) -> None:
    i = rnd.randrange(len(b)) if rnd.random() < 0.8 else 0  # the header too, now and then
    b[i:i + 16] = bytes(len(b[i:i + 16]))


def _truncate(rnd: random.Random, b: bytearray) -> None:
    del b[rnd.randrange(len(b)):]


def _delete(rnd: random.Random, b: bytearray) -> None:
    i = rnd.randrange(len(b))
    del b[i:i + rnd.randint(1, 4096)]


def _duplicate(rnd: random.Random, b: bytearray) -> None:
    i = rnd.randrange(len(b))
    chunk = b[i:i + rnd.randint(1, 4096)]
    j = rnd.randrange(len(b))
    b[j:j] = chunk


def _insert(rnd: random.Random, b: bytearray) -> None:
    i = rnd.randrange(len(b))
    b[i:i] = rnd.randbytes(rnd.randint(1, 512))


MUTATIONS: dict[str, Callable[[random.Random, bytearray], None]] = {
    "bitflip": _flip, "bytes": _bytes, "zero16": _zero_block, "truncate": _truncate,
    "delete": _delete, "duplicate": _duplicate, "insert": _insert,
}


def make_seeds(folder: Path, seed: int) -> list[Path]:
    """A recording segment of a few seconds of the loopback flight (50 Hz IMU: small, fast)."""
    plan = LoopbackPlan(duration_s=6.0, speedup=4.0, imu_rate_hz=50.0, camera=False,
                        denied=False, spoof=False, seed=seed)
    fly_loopback(plan, None, record_dir=str(folder / "rec"))
    return [next((folder / "rec").rglob(f"*{SEGMENT_SUFFIX}"))]


def head_of(path: Path, folder: Path, max_bytes: int) -> Path:
    """The first ``max_bytes`` of a log (a long log's head is a shorter log of the same kind)."""
    out = folder / path.name
    with path.open("rb") as f:
        out.write_bytes(f.read(max_bytes))
    return out


class _Timeout(Exception):
    pass


class _Tracebacks(logging.Handler):
    """A traceback the product logged instead of raising still escaped its handling."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.last: str = ""

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info:
            self.last = f"{record.name}: {record.getMessage()[:200]}"


TRACEBACKS = _Tracebacks()


def _on_alarm(signum: int, frame: object) -> None:
    raise _Timeout


def _case(args: tuple[int, int, str, bytes, float, str]) -> tuple[int, str, str]:
    """One case in a worker: (case, outcome, detail)."""
    from companion.cli import main

    case, seed, name, seed_bytes, timeout_s, workdir = args
    rnd = random.Random(seed * 1_000_003 + case)
    kind = rnd.choice(list(MUTATIONS))
    data = bytearray(seed_bytes)
    MUTATIONS[kind](rnd, data)
    path = Path(workdir) / f"{os.getpid()}-{name}"
    path.write_bytes(bytes(data))
    signal.signal(signal.SIGALRM, _on_alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    if TRACEBACKS not in logging.getLogger().handlers:
        logging.getLogger().addHandler(TRACEBACKS)
    TRACEBACKS.last = ""
    sink = io.StringIO()
    try:
        with contextlib.redirect_stderr(sink), contextlib.redirect_stdout(sink):
            rc = main(["replay", str(path), "--rate-hz", "1"])
        if TRACEBACKS.last:
            return case, f"{name}:escape", f"{name} {kind} case {case}: {TRACEBACKS.last}"
        return case, f"{name}:rc{rc}", ""
    except _Timeout:
        return case, f"{name}:hang", f"{name} {kind} case {case}: over {timeout_s:.0f} s"
    except BaseException as exc:
        return case, f"{name}:escape", f"{name} {kind} case {case}: {type(exc).__name__}: {exc}"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        path.unlink(missing_ok=True)


def run(cases: int, seed: int, extra_seeds: list[Path], timeout_s: float = 30.0,
        workers: int = 2) -> Tally:
    tally = Tally("files→replay")
    with tempfile.TemporaryDirectory(prefix="companion-fuzz-") as tmp:
        folder = Path(tmp)
        seeds = make_seeds(folder, seed) + [head_of(p, folder, MAX_SEED_BYTES)
                                            for p in extra_seeds if p.is_file()]
        tally.figures["seeds"] = {p.name: p.stat().st_size for p in seeds}
        blobs = [(p.name, p.read_bytes()) for p in seeds]
        jobs = [(i, seed, *blobs[i % len(blobs)], timeout_s, tmp) for i in range(cases)]
        t0 = time.monotonic()
        ctx = multiprocessing.get_context("fork")
        with ctx.Pool(workers, maxtasksperchild=200) as pool:
            for _, outcome, detail in pool.imap_unordered(_case, jobs, chunksize=4):
                tally.cases += 1
                tally.outcomes[outcome] += 1
                if outcome.endswith(":escape"):
                    tally.escape(detail)
                elif outcome.endswith(":hang"):
                    tally.hang(detail)
        tally.figures["seconds"] = round(time.monotonic() - t0, 1)
    return tally
