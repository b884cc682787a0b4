"""Output paths that cannot be written are refused before the work, with exit status 2 and a
reason, never a traceback after a whole replay or flight."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from companion.cli import main
from companion.cli.paths import output_problem


def test_output_problem_names_each_reason(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    assert output_problem(None) is None
    assert output_problem(tmp_path / "new.csv") is None
    assert output_problem(tmp_path / "new" / "deeper", folder=True) is None  # created
    assert "does not exist" in output_problem(tmp_path / "missing" / "x.csv")
    assert "is a folder" in output_problem(tmp_path)
    assert "not a folder" in output_problem(tmp_path / "file", folder=True)
    assert "not a folder" in output_problem(tmp_path / "file" / "sub", folder=True)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_output_problem_read_only_folder(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert "not writable" in output_problem(ro / "x.csv")
    finally:
        ro.chmod(0o700)


@pytest.mark.parametrize("option", ["--out", "--report"])
def test_replay_refuses_unwritable_output_before_reading(tlog_path, tmp_path, capsys, option,
                                                         monkeypatch) -> None:
    import companion.logs as logs

    monkeypatch.setattr(logs, "read_log", lambda *a, **k: pytest.fail("the log was read"))
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    target = tmp_path / "missing" / "est.csv" if option == "--out" else blocker
    assert main(["replay", str(tlog_path), option, str(target)]) == 2
    err = capsys.readouterr().err
    assert f"companion replay: {option}:" in err and "Traceback" not in err


def test_sim_refuses_json_into_missing_folder_before_flying(tmp_path, capsys, monkeypatch):
    import companion.loopback.flight as flight

    monkeypatch.setattr(flight, "run_loopback", lambda *a, **k: pytest.fail("the flight ran"))
    assert main(["sim", "--json", str(tmp_path / "missing" / "sim.json")]) == 2
    assert "companion sim: --json: folder" in capsys.readouterr().err
