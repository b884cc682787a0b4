"""``companion sim`` as a process: signals stop it cleanly with a partial summary, its renderer
process never outlives it, and a speedup the machine cannot keep up with is said, not hidden."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.loopback.flight import SIM_IMAGE_DIR

REPO = Path(__file__).resolve().parents[2]
needs_sim_map = pytest.mark.skipif(not SIM_IMAGE_DIR.exists(), reason="no sim image shipped")


def _sim(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "companion", "sim", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for a reaper that may never come counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def _wait_flying(proc: subprocess.Popen) -> int:
    """Wait for the first progress line (the flight has started); the renderer's pid."""
    line = proc.stderr.readline()
    assert line.startswith("sim "), line + proc.stderr.read()
    (child,) = _children(proc.pid)
    return child


def _gone_within(pid: int, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if not _alive(pid):
            return True
        time.sleep(0.1)
    return False


@needs_sim_map
@pytest.mark.timeout(180)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_signal_stops_the_sim_with_a_partial_summary(tmp_path, sig):
    out = tmp_path / "s.json"
    proc = _sim("--duration", "100", "--speedup", "2", "--json", str(out))
    try:
        renderer = _wait_flying(proc)
        time.sleep(2.0)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig.value, stderr
    assert re.search(rf"PARTIAL: flight stopped early by +{sig.name}\n", stdout)
    assert f"stopped by {sig.name}" in stderr and "Traceback" not in stderr
    summary = json.loads(out.read_text())
    assert summary["partial"] is True and summary["stopped_by"] == sig.name
    assert 0 < summary["duration_s"] < 60
    assert _gone_within(renderer, 10.0)


@needs_sim_map
@pytest.mark.timeout(120)
def test_renderer_dies_with_a_killed_sim():
    proc = _sim("--duration", "100", "--speedup", "2")
    try:
        renderer = _wait_flying(proc)
        proc.kill()
        proc.wait(timeout=30)
        assert _gone_within(renderer, 10.0)
    finally:
        proc.kill()
        if _alive(renderer):
            os.kill(renderer, signal.SIGKILL)


@pytest.mark.timeout(120)
def test_speedup_the_machine_cannot_keep_up_with_is_a_warning_and_exit_4(tmp_path):
    out = tmp_path / "s.json"
    proc = _sim("--duration", "20", "--speedup", "1000", "--no-camera", "--json", str(out))
    _, stderr = proc.communicate(timeout=110)
    assert proc.returncode == 4, stderr
    assert "WARNING: the loopback did not keep up at speedup 1000" in stderr
    assert json.loads(out.read_text())["pace_problem"].startswith("the loopback did not")
