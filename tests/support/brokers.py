"""A real Mosquitto broker per test, on a free loopback port, that a test can kill and restart."""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Broker:
    """``mosquitto -c <config>``: by default on 127.0.0.1:port, no persistence, anonymous;
    or a given configuration text whose plain loopback listener is ``port``."""

    def __init__(self, workdir: Path, conf: str | None = None, port: int | None = None,
                 name: str = "mosquitto") -> None:
        self.port = port or free_port()
        self.url = f"mqtt://127.0.0.1:{self.port}"
        self.conf = workdir / f"{name}.conf"
        self.conf.write_text(conf if conf is not None else (
            f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n"))
        self.log = workdir / f"{name}.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=log, stderr=log)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited: {self.log.read_text()}")
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
                return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("mosquitto did not start listening")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.proc = None


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    if not Path(MOSQUITTO).exists():
        pytest.skip("mosquitto is not installed (apt-get install mosquitto)")
    b = Broker(tmp_path)
    b.start()
    yield b
    b.kill()


class BrokerFactory:
    """For tests that run several brokers with their own configurations (killed at teardown)."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.started: list[Broker] = []

    @staticmethod
    def free_port() -> int:
        return free_port()

    def start(self, conf: str, port: int, name: str) -> Broker:
        broker = Broker(self.workdir, conf, port=port, name=name)
        self.started.append(broker)
        broker.start()
        return broker


@pytest.fixture
def brokers(tmp_path: Path) -> Iterator[BrokerFactory]:
    if not Path(MOSQUITTO).exists():
        pytest.skip("mosquitto is not installed (apt-get install mosquitto)")
    factory = BrokerFactory(tmp_path)
    yield factory
    for broker in factory.started:
        broker.kill()
