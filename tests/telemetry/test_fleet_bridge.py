"""docs/fleet.md's Mosquitto setup run for real: a vehicle broker bridged over TLS with a
password to a ground broker with per-vehicle ACLs, the companion publisher on the vehicle side,
a fleet model on the ground side, and the bridge's Last Will when the vehicle broker dies."""

from __future__ import annotations

import asyncio
import os
import pwd
import shutil
import subprocess
import time
from pathlib import Path

import aiomqtt
import numpy as np
import pytest

from companion.monitor.fleet import FleetModel
from companion.telemetry import MqttConfig, TelemetryPublisher
from companion.types import NavState

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy" / "mosquitto"


def _configure(text: str, values: dict[str, list[str]]) -> str:
    """Replace the value of each listed directive, in order of appearance; all must be used."""
    pending = {k: list(v) for k, v in values.items()}
    out = []
    for line in text.splitlines():
        key = line.split(" ", 1)[0]
        if key in pending and pending[key] and not line.startswith("#"):
            line = f"{key} {pending[key].pop(0)}"
        out.append(line)
    left = {k: v for k, v in pending.items() if v}
    assert not left, f"directives not found in the shipped config: {left}"
    # run as ourselves: as root, mosquitto would switch to a user who cannot read tmp_path
    return "\n".join(out) + f"\nuser {pwd.getpwuid(os.getuid()).pw_name}\n"


def _certificates(d: Path) -> None:
    """A throw-away CA and a server certificate for 127.0.0.1 (EC keys: fast to make)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    run = lambda *a: subprocess.run(["openssl", *a], cwd=d, check=True,  # noqa: E731
                                    capture_output=True, timeout=30)
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.crt", "-days", "2",
        "-subj", "/CN=companion test CA")
    run("req", *ec, "-keyout", "ground.key", "-out", "ground.csr", "-subj", "/CN=127.0.0.1")
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    run("x509", "-req", "-in", "ground.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "ground.crt", "-days", "2", "-extfile", "san.ext")


def _state(t_s: float) -> NavState:
    return NavState(t_s=t_s, lat_deg=47.02, lon_deg=-99.15, height_m=900.0,
                    vel_ned_mps=np.zeros(3), q_nb=np.array([1.0, 0, 0, 0]), euler_rad=np.zeros(3),
                    accel_bias_mps2=np.zeros(3), gyro_bias_radps=np.zeros(3), cov=np.eye(15))


@pytest.mark.timeout(60)
def test_vehicle_bridge_to_ground_with_tls_acl_and_link_loss(tmp_path, brokers):
    for tool in ("mosquitto_passwd", "openssl"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed (apt-get install mosquitto openssl)")
    _certificates(tmp_path)
    passwd = tmp_path / "passwd"
    subprocess.run(["mosquitto_passwd", "-b", "-c", str(passwd), "uav7", "s3cret"], check=True)
    acl = tmp_path / "companion.acl"
    shutil.copy(DEPLOY / "ground.acl", acl)

    tls_port, local_port, vehicle_port = (brokers.free_port() for _ in range(3))
    ground_conf = _configure((DEPLOY / "ground.conf").read_text(), {
        "listener": [f"{tls_port} 127.0.0.1", f"{local_port} 127.0.0.1"],
        "certfile": [str(tmp_path / "ground.crt")],
        "keyfile": [str(tmp_path / "ground.key")],
        "cafile": [str(tmp_path / "ca.crt")],
        "password_file": [str(passwd)],
        "acl_file": [str(acl)],
        "persistence": ["false"],
        "persistence_location": [str(tmp_path) + "/"],
    })
    vehicle_conf = _configure((DEPLOY / "vehicle-bridge.conf").read_text(), {
        "listener": [f"{vehicle_port} 127.0.0.1"],
        "address": [f"127.0.0.1:{tls_port}"],
        "remote_password": ["s3cret"],
        "bridge_cafile": [str(tmp_path / "ca.crt")],
        "restart_timeout": ["1 2"],
    })
    ground = brokers.start(ground_conf, local_port, "ground")
    vehicle = brokers.start(vehicle_conf, vehicle_port, "vehicle")
    asyncio.run(_exercise(ground, vehicle, tls_port, tmp_path / "ca.crt"))


async def _exercise(ground, vehicle, tls_port: int, ca_file: Path) -> None:
    model = FleetModel()

    async def watch() -> None:
        async with aiomqtt.Client("127.0.0.1", ground.port) as client:
            await client.subscribe(model.subscription(), qos=1)
            async for m in client.messages:
                model.ingest(str(m.topic), bytes(m.payload), time.monotonic())

    async def until(predicate, what: str, timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < deadline, f"timed out waiting for {what}: {model.vehicles}"
            await asyncio.sleep(0.05)

    watcher = asyncio.create_task(watch())
    pub = TelemetryPublisher(MqttConfig.from_dict({"url": vehicle.url, "vehicle": "uav7"}))
    pub.start()
    try:
        await until(lambda: "uav7" in model.vehicles and model.vehicles["uav7"].bridge == "up",
                    "the bridge notification")
        for i in range(5):
            pub.publish_state(_state(float(i)))
            await asyncio.sleep(0.25)
        pub.publish_event("gnss_lost", "bridged event", severity="warning")
        await until(lambda: len(model.vehicles["uav7"].track) >= 3, "bridged states")
        await until(lambda: model.vehicles["uav7"].events, "the bridged event")
        assert model.vehicles["uav7"].status == "online"

        # straight to the ground over TLS with a password: the ACL refuses uav7's credentials
        # another vehicle's subtree (acknowledged, then dropped) and accepts its own
        direct = MqttConfig.from_dict({"url": f"mqtts://uav7:s3cret@127.0.0.1:{tls_port}",
                                       "vehicle": "uav7", "ca_file": str(ca_file),
                                       "client_id": "uav7-direct"})
        async with aiomqtt.Client(direct.host, direct.port, username="uav7",
                                  password="s3cret", tls_context=direct.ssl_context()) as c:
            await c.publish("companion/uav8/status", b"online", qos=1)
        tls_pub = TelemetryPublisher(direct)
        tls_pub.start()
        tls_pub.publish_event("link_restored", "direct over TLS")
        await until(lambda: any(e["message"] == "direct over TLS"
                                for e in model.vehicles["uav7"].events), "the TLS publisher")
        await tls_pub.stop()
        assert "uav8" not in model.vehicles

        vehicle.kill()  # the vehicle's broker dies with the link: the ground hears the Will
        await until(lambda: model.vehicles["uav7"].bridge == "down", "the bridge's Last Will")
        assert model.vehicles["uav7"].link_status() == "no-link"
        assert all(v.invalid == 0 for v in model.vehicles.values())
    finally:
        await pub.stop(timeout_s=0.5)
        watcher.cancel()
        await asyncio.gather(watcher, return_exceptions=True)
