"""Deployment: the systemd unit verifies, and sd_notify datagrams reach a real AF_UNIX socket."""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import subprocess
from pathlib import Path

import pytest

from companion.service import sdnotify

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "systemd" / "companion.service"
SYSTEM_UNITS = Path("/usr/lib/systemd/system")


def _unit_settings() -> dict[str, list[str]]:
    settings: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        if "=" in line and not line.lstrip().startswith(("#", "[")):
            key, value = line.split("=", 1)
            settings.setdefault(key.strip(), []).append(value.strip())
    return settings


def test_unit_has_the_required_settings():
    s = _unit_settings()
    assert s["Type"] == ["notify"] and s["Restart"] == ["on-failure"]
    assert s["ExecStart"] == [
        "/opt/companion/venv/bin/companion run --config /etc/companion/companion.toml"
    ]
    assert int(s["WatchdogSec"][0]) > 0 and s["User"] == ["companion"]
    for key in ("NoNewPrivileges", "PrivateTmp", "ProtectHome"):
        assert s[key] == ["yes"], key
    assert s["ProtectSystem"] == ["strict"] and "/var/lib/companion" in s["ReadWritePaths"]
    assert set(s["SupplementaryGroups"][0].split()) == {"dialout", "video"}
    assert "AF_UNIX" in s["RestrictAddressFamilies"][0]  # the notify socket itself
    assert any("ttyAMA" in d for d in s["DeviceAllow"]) and s["MemoryMax"]


def test_systemd_analyze_verify_passes(tmp_path):
    """Verified in a scratch root holding the unit, the system units and a stand-in ExecStart."""
    tool = shutil.which("systemd-analyze")
    if tool is None or not SYSTEM_UNITS.is_dir():
        pytest.skip("systemd-analyze is missing (apt-get install systemd)")
    exe = tmp_path / "opt/companion/venv/bin/companion"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    (tmp_path / "etc/systemd/system").mkdir(parents=True)
    shutil.copy(UNIT, tmp_path / "etc/systemd/system/companion.service")
    shutil.copytree(SYSTEM_UNITS, tmp_path / "usr/lib/systemd/system", symlinks=True)
    result = subprocess.run(
        [tool, "verify", f"--root={tmp_path}", "companion.service"],
        capture_output=True, text=True, timeout=60,
    )
    # verify exits 0 on unknown keys and bad values too, so any output at all is a failure
    assert result.returncode == 0 and result.stdout + result.stderr == "", result.stderr


@pytest.fixture
def notify_socket(tmp_path, monkeypatch):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify.sock"
    sock.bind(str(path))
    sock.settimeout(5)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    yield sock
    sock.close()


def test_ready_status_watchdog_stopping_arrive(notify_socket):
    assert sdnotify.ready("link up: /dev/ttyAMA0")
    assert notify_socket.recv(4096) == b"READY=1\nSTATUS=link up: /dev/ttyAMA0"
    assert sdnotify.watchdog()
    assert notify_socket.recv(4096) == b"WATCHDOG=1"
    assert sdnotify.status("vision stale\nsecond line dropped")
    assert notify_socket.recv(4096) == b"STATUS=vision stale"
    assert sdnotify.stopping()
    assert notify_socket.recv(4096) == b"STOPPING=1"


def test_abstract_namespace_socket(monkeypatch):
    name = f"companion-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(5)
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert sdnotify.watchdog()
        assert sock.recv(4096) == b"WATCHDOG=1"


def test_outside_systemd_every_call_is_a_harmless_no_op(monkeypatch, tmp_path):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert not sdnotify.ready()
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens"))
    assert not sdnotify.watchdog()


def test_watchdog_loop_pings_only_while_healthy(notify_socket, monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "20000")  # ping every 10 ms
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    verdicts = [True, True, False, False, False, True]
    calls: list[bool] = []

    def healthy() -> bool:
        calls.append(verdicts[len(calls)] if len(calls) < len(verdicts) else False)
        return calls[-1]

    async def main() -> None:
        task = asyncio.create_task(sdnotify.watchdog_loop(healthy))
        while len(calls) < len(verdicts) + 1:
            await asyncio.sleep(0.005)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    asyncio.run(main())
    notify_socket.setblocking(False)
    pings = []
    while True:
        try:
            pings.append(notify_socket.recv(64))
        except BlockingIOError:
            break
    assert pings == [b"WATCHDOG=1"] * sum(calls)  # one per healthy verdict, none otherwise
    monkeypatch.delenv("WATCHDOG_USEC")
    asyncio.run(asyncio.wait_for(sdnotify.watchdog_loop(healthy), 5))  # no watchdog: returns


def test_watchdog_interval(monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "10000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert sdnotify.watchdog_interval_s() == 5.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert sdnotify.watchdog_interval_s() == 5.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert sdnotify.watchdog_interval_s() is None
    monkeypatch.delenv("WATCHDOG_PID")
    for bad in ("", "abc", "0", "-5"):
        monkeypatch.setenv("WATCHDOG_USEC", bad)
        assert sdnotify.watchdog_interval_s() is None


INSTALLER = REPO / "tools" / "install_pi.sh"


def test_install_script_parses_and_dry_runs_every_step():
    assert subprocess.run(["bash", "-n", str(INSTALLER)], timeout=30).returncode == 0
    result = subprocess.run(["bash", str(INSTALLER), "--dry-run", "--with-mosquitto"],
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stderr
    steps = [line[2:] for line in result.stdout.splitlines() if line.startswith("+ ")]
    joined = "\n".join(steps)
    assert "useradd --system --user-group --home-dir /var/lib/companion" in joined
    assert "usermod -a -G dialout,video companion" in joined
    assert f"/opt/companion/venv/bin/python -m pip install -q --upgrade {REPO}" in joined
    assert "companion config --check /etc/companion/companion.toml" in joined
    assert f"install -m 0644 {UNIT} /etc/systemd/system/companion.service" in joined
    assert steps[-1] == "systemctl enable companion.service"  # not started unless --start
    bad = subprocess.run(["bash", str(INSTALLER), "--bogus"], capture_output=True, text=True,
                         timeout=30)
    assert bad.returncode == 2 and "unknown option" in bad.stderr
