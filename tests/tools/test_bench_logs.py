"""tools/bench_logs.py: one row per log, a log that raises or hangs is a row, JSON as the table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from companion.logs import find_logs
from tests.support.logfiles import SHARED, need, write_tlog
from tests.support.tools import load_tool


@pytest.fixture(scope="module")
def bench():
    return load_tool("bench_logs")


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("logs")
    (root / "sub").mkdir()
    write_tlog(root / "sub" / "flight.tlog", seconds=12.0, speed_mps=3.0)
    (root / "garbage.bin").write_bytes(b"not a log at all" * 10)
    (root / "notes.txt").write_text("ignored: not a log suffix")
    return root


def test_every_log_is_a_row_and_json_has_the_table_keys(bench, folder, tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    assert bench.main([str(folder), "--json", str(out), "--timeout-s", "300"]) == 0
    doc = json.loads(out.read_text())
    rows = {r["log"]: r for r in doc["rows"]}
    assert set(rows) == {"flight.tlog", "garbage.bin"}  # recursive, by suffix
    keys = {k for k, _, _ in bench.COLUMNS}
    assert keys <= set(doc["totals"]) and all(keys <= set(r) for r in rows.values())
    flight = rows["flight.tlog"]
    assert flight["estimates"] > 50 and flight["status"].startswith("navigating")
    assert flight["imu_hz"] == pytest.approx(50.0, rel=0.05)
    assert flight["gnss_hz"] == pytest.approx(5.0, rel=0.05)
    assert flight["dist_median_m"] < 2.0 and flight["spoof_claims"] == 0
    assert flight["gnss_accepted_pct"] > 90.0 and math.isfinite(flight["nis_mean"])
    assert rows["garbage.bin"]["status"].startswith("refused: ")
    assert doc["totals"]["estimates"] == flight["estimates"]
    table = capsys.readouterr().out
    assert "| flight.tlog |" in table and "| 2 logs |" in table


def test_a_hanging_log_is_a_timeout_row(bench, folder) -> None:
    row = bench.bench_log(folder / "sub" / "flight.tlog", timeout_s=0.001)
    assert row["status"].startswith("timeout") and row["estimates"] == 0


def test_a_raising_log_is_a_row(bench, folder, monkeypatch) -> None:
    def boom(path: Path, init_mode: str) -> dict:
        raise KeyError("TimeUS")

    monkeypatch.setattr(bench, "bench_one", boom)
    row = bench.bench_log(folder / "sub" / "flight.tlog", timeout_s=60.0)
    assert row["status"].startswith("raised KeyError") and row["log"] == "flight.tlog"


def test_a_real_quad_log_tracks_its_gnss_without_a_spoofing_claim(bench) -> None:
    """rrc_cuav_quad_hover_goodprop_1 (ArduCopter 4.1, 25 Hz IMU): before the integrity
    verdict "GNSS spoofing suspected" on healthy GNSS, then 513 m median / 3.1 km max away."""
    log = need(SHARED / "reallogs" / "ardupilot" / "rrc_cuav_quad_hover_goodprop_1.bin")
    assert len(find_logs([log.parents[1]])) >= 16
    row = bench.bench_one(log, "auto")
    assert row["spoof_claims"] == 0 and row["resets"] == 0
    assert row["dist_median_m"] <= 2.0 and row["dist_max_m"] <= 15.0
    assert "diverged" not in row["status"]
