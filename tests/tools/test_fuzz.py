"""The fuzzing bench on a small scale, in CI: each target's hostile inputs meet the real thing
(a running service on 127.0.0.1 UDP, ``companion replay``, the monitor on a real Mosquitto) and
nothing escapes or hangs. ``tools/fuzz.py`` runs the full 10^6 frames / 10^4 mutations."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

from fuzzing import at_monitor, at_replay, at_service  # noqa: E402
from fuzzing.frames import MUTATIONS, frames  # noqa: E402


def test_frames_are_seeded_and_cover_every_mutation():
    a, b = frames(3), frames(3)
    first = [next(a) for _ in range(2000)]
    assert first == [next(b) for _ in range(2000)]
    assert {kind for kind, _ in first} == set(MUTATIONS)


def test_hostile_frames_at_a_running_service():
    plan = at_service.Plan(frames=6000, rate_fps=6000.0, bursts=1, seed=2, warmup_s=12.0,
                           window_s=12.0)
    tally = at_service.run(plan)
    assert tally.cases == 6000
    assert tally.escapes == 0 and tally.hangs == 0, tally.examples
    assert len(tally.recovery_s) == 1 and tally.recovery_s[0] < 12.0
    # forged fixes with random stamps were taken "now": a spoofing suspicion per burst, the
    # INS coasting 10 sigma away (the 10^6 run); now refused at the link by their stamps
    assert tally.figures["link_counters"]["gnss_time_ahead"] > 0
    assert all(gnss != "spoof_suspected" for _, gnss, _ in tally.figures["health"])
    assert max(tally.figures["max_error_per_burst_sigma"]) < 4.0


def test_damaged_files_at_replay():
    shared = [ROOT / p for p in at_replay.SHARED_SEEDS]
    tally = at_replay.run(24, seed=5, extra_seeds=shared, timeout_s=60.0)
    assert tally.cases == 24
    assert tally.escapes == 0 and tally.hangs == 0, tally.examples
    assert sum(tally.outcomes.values()) == 24


def test_hostile_payloads_at_the_monitor():
    tally = at_monitor.run(300, bursts=2, seed=7)
    if tally.skipped:
        pytest.skip(tally.skipped)
    assert tally.cases == 300
    assert tally.escapes == 0 and tally.hangs == 0, tally.examples
    assert tally.figures["vehicles_kept"] <= 100
