"""The ground side: fleet model, dashboard text, map tiles, HTTP server, `companion monitor`."""

from __future__ import annotations

import asyncio
import http.client
import json
import math
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import aiomqtt
import cv2
import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin
from support.telemetry import LAT0, LON0, nav_state

from companion.monitor import dashboard
from companion.monitor.fleet import FleetModel
from companion.monitor.tiles import MapTiles
from companion.monitor.web import WebMonitor
from companion.telemetry import MqttConfig, TelemetryPublisher, payloads
from companion.types import VisionFix

REPO = Path(__file__).resolve().parents[2]


def circle_track(n: int) -> list[tuple[float, float]]:
    angles = [2.0 * math.pi * i / n for i in range(n)]
    return [(LAT0 + 0.004 * math.sin(a), LON0 + 0.006 * math.cos(a)) for a in angles]


@pytest.fixture(scope="module")
def geotiff(tmp_path_factory) -> Path:
    """A 3-band UTM 14N GeoTIFF, 5 m/px, around (LAT0, LON0): red 200, green by column, blue 40."""
    path = tmp_path_factory.mktemp("map") / "synthetic.tif"
    width, height = 400, 300
    rgb = np.empty((3, height, width), np.uint8)
    rgb[0] = 200
    rgb[1] = np.linspace(1, 255, width, dtype=np.uint8)[None, :]
    rgb[2] = 40
    # UTM 14N easting/northing near 47.02 N, 99.155 W
    transform = from_origin(487_000.0, 5_208_000.0, 5.0, 5.0)
    with rasterio.open(path, "w", driver="GTiff", width=width, height=height, count=3,
                       dtype="uint8", crs="EPSG:26914", transform=transform, nodata=0) as ds:
        ds.write(rgb)
    return path


def _msg(topic_name: str, payload: dict) -> tuple[str, bytes]:
    return topic_name, payloads.encode(payload)


# ---- fleet model and dashboard ----------------------------------------------------------------

def test_fleet_model_ingests_validates_and_serves_news():
    model = FleetModel()
    for seq, (lat, lon) in enumerate(circle_track(10)):
        ok = model.ingest("companion/uav1/state",
                          payloads.encode(payloads.state_payload(nav_state(seq, lat, lon), "uav1",
                                                                 seq, 1.7e9)), rx_s=seq)
        assert ok
    fix = VisionFix(t_s=1.0, ok=True, lat_deg=LAT0, lon_deg=LON0, cov_neh=np.eye(3))
    assert model.ingest("companion/uav1/fix",
                        payloads.encode(payloads.fix_payload(fix, "uav1", 0, 1.7e9)), 10.0)
    assert model.ingest("companion/uav1/status", b"online", 10.0)
    # rejected: bad JSON, schema violation, a payload naming another vehicle, a foreign topic
    assert not model.ingest("companion/uav1/state", b"{not json", 11.0)
    assert not model.ingest("companion/uav1/state", b'{"schema": "companion/state/1"}', 11.0)
    other = payloads.state_payload(nav_state(0.0), "uav2", 0, 1.7e9)
    assert not model.ingest("companion/uav1/state", payloads.encode(other), 11.0)
    assert not model.ingest("companion/uav1/status", b"maybe", 11.0)
    assert not model.ingest("elsewhere/x", b"1", 11.0)
    view = model.vehicles["uav1"]
    assert view.invalid == 4 and view.last_invalid.startswith("status:") and model.invalid == 1
    assert view.status == "online" and len(view.track) == 10 and len(view.fixes) == 1
    full = model.snapshot(0, now_s=12.0)
    assert len(full["vehicles"]["uav1"]["track"]) == 10
    news = model.snapshot(full["version"], now_s=12.0)
    assert news["vehicles"]["uav1"]["track"] == [] and news["vehicles"]["uav1"]["age_s"] == 2.0
    json.dumps(full, allow_nan=False)


def test_only_one_vehicle_when_asked():
    model = FleetModel(vehicle="uav2")
    assert model.subscription() == "companion/uav2/#"
    assert not model.ingest("companion/uav1/status", b"online", 0.0)
    assert model.ingest("companion/uav2/status", b"online", 0.0)
    assert list(model.vehicles) == ["uav2"]


def test_fix_rate_over_vehicle_time():
    model = FleetModel()
    for i in range(21):  # 2 Hz for 10 s, every 4th rejected
        fix = VisionFix(t_s=i * 0.5, ok=i % 4 != 0, lat_deg=LAT0, lon_deg=LON0,
                        reason="" if i % 4 else "low quality")
        model.ingest("companion/a/fix", payloads.encode(payloads.fix_payload(fix, "a", i, 1.7e9)),
                     rx_s=float(i))
    rate, ok_ratio = model.vehicles["a"].fix_rate_hz()
    assert rate == pytest.approx(2.0) and ok_ratio == pytest.approx(15 / 21)


def test_dashboard_text():
    model = FleetModel()
    model.ingest("companion/uav1/state",
                 payloads.encode(payloads.state_payload(nav_state(5.0), "uav1", 3, 1.7e9)), 1.0)
    model.ingest("companion/uav1/status", b"online", 1.0)
    event = payloads.event_payload("spoofing_suspected", "NIS 41 > 16.3", "critical", {}, "uav1",
                                   0, 5.0, 1.7e9)
    model.ingest("companion/uav1/events", payloads.encode(event), 1.0)
    text = dashboard.render(model, now_s=1.5, colour=False, title="test")
    assert "\x1b[" not in text
    row = next(line for line in text.splitlines() if line.startswith("uav1"))
    assert "online" in row and "47.020000" in row and "gnss=ok" in row
    assert "  90" in row  # heading, deg
    assert "CRITICAL" in text and "spoofing_suspected: NIS 41 > 16.3" in text
    assert "vehicle uav1" in text and "1σ NED   2.0   2.0   2.0 m" in text
    coloured = dashboard.render(model, now_s=1.5, colour=True)
    assert "\x1b[32monline" in coloured


# ---- tiles and HTTP -----------------------------------------------------------------------------

def _tile_of(lat: float, lon: float, z: int) -> tuple[int, int]:
    n = 2**z
    x = int((lon + 180.0) / 360.0 * n)
    y = int((1.0 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2.0 * n)
    return x, y


def test_map_tiles_from_geotiff(geotiff):
    tiles = MapTiles(geotiff.parent)  # a folder is searched for GeoTIFFs
    info = tiles.info()
    west, south, east, north = info["bounds"]
    assert west < LON0 < east and south < LAT0 < north
    assert info["native_zoom"] == 15  # 5 m/px at 47 deg N
    x, y = _tile_of(LAT0, LON0, 16)
    png = tiles.render(16, x, y, "png")
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image.shape == (256, 256, 4)
    assert image[128, 128, 3] == 255 and image[128, 128, 2] == 200 and image[128, 128, 0] == 40
    jpg = tiles.render(16, x, y, "jpg")
    assert jpg[:3] == b"\xff\xd8\xff"
    assert tiles.render(16, x + 50, y, "png") is None  # outside the map
    assert tiles.render(3, 99, 0, "png") is None  # not a tile
    tiles.close()


def test_map_tiles_rejects_a_folder_without_maps(tmp_path):
    with pytest.raises(ValueError, match="no GeoTIFF"):
        MapTiles(tmp_path)
    with pytest.raises(ValueError, match="no such file"):
        MapTiles(tmp_path / "missing")


def _get(url: str) -> tuple[int, bytes, str]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.read(), r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as e:
        return e.code, e.read(), ""


def test_http_server_routes_and_bad_requests(geotiff):
    async def main():
        model = FleetModel()
        model.ingest("companion/uav1/status", b"online", 0.0)
        server = WebMonitor(model, MapTiles(geotiff))
        port = await server.start("127.0.0.1", 0)
        base = f"http://127.0.0.1:{port}"
        try:
            got = {p: await asyncio.to_thread(_get, base + p) for p in (
                "/", "/app.js", "/api/map", "/api/fleet?since=0", "/api/fleet?since=x",
                "/../../etc/passwd", "/tiles/16/{}/{}.png".format(*_tile_of(LAT0, LON0, 16)),
                "/tiles/16/0/0.png")}
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(b"POST /api/fleet HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
                         b"GARBAGE NONSENSE\r\n\r\n")
            await writer.drain()
            post_reply = await reader.readline()
            writer.close()
        finally:
            await server.close()
        return got, post_reply

    got, post_reply = asyncio.run(main())
    assert got["/"][0] == 200 and b"points-drawn" in got["/"][1]
    assert got["/app.js"][2].startswith("text/javascript")
    assert json.loads(got["/api/map"][1])["native_zoom"] == 15
    assert json.loads(got["/api/fleet?since=0"][1])["vehicles"]["uav1"]["status"] == "online"
    assert got["/api/fleet?since=x"][0] == 400
    assert got["/../../etc/passwd"][0] == 404
    tile = next(v for k, v in got.items() if k.startswith("/tiles/16/") and "/0/0." not in k)
    assert tile[0] == 200 and tile[1][:8] == b"\x89PNG\r\n\x1a\n"
    assert got["/tiles/16/0/0.png"][0] == 404
    assert post_reply.startswith(b"HTTP/1.1 405")


def test_http_server_answers_only_hosts_that_name_it():
    """DNS rebinding: a page on evil.example re-binds its name to 127.0.0.1; the browser then
    sends Host: evil.example, which must not reach the page or the API."""

    def fetch(port: int, host: str | None) -> int:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        try:
            conn.putrequest("GET", "/api/fleet?since=0", skip_host=True)
            if host is not None:
                conn.putheader("Host", host)
            conn.endheaders()
            return conn.getresponse().status
        finally:
            conn.close()

    hosts = ("evil.example", "evil.example:8080", "127.0.0.1.evil.example", "", None,
             "127.0.0.1:8080", "localhost:8080", "[::1]:8080", "10.1.2.3", "ground.lan:80",
             "GROUND.lan")

    async def main():
        server = WebMonitor(FleetModel(), None, allowed_hosts=frozenset({"Ground.LAN"}))
        port = await server.start("127.0.0.1", 0)
        try:
            return {h: await asyncio.to_thread(fetch, port, h) for h in hosts}, \
                server.refused_hosts
        finally:
            await server.close()

    got, refused = asyncio.run(main())
    assert [got[h] for h in hosts[:5]] == [421] * 5
    assert [got[h] for h in hosts[5:]] == [200] * 6
    assert refused == 5


# ---- the command end to end -------------------------------------------------------------------

def _monitor(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "companion", "monitor", *args], cwd=REPO,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )


def _publish_track(url: str, vehicle: str, n: int) -> None:
    """n states (the fake clock steps 0.2 s so the 5 Hz limit keeps all), 1 fix in 5, health."""

    async def main():
        now = [0.0]
        pub = TelemetryPublisher(MqttConfig.from_dict({"url": url, "vehicle": vehicle}),
                                 clock=lambda: now[0])
        pub.start()
        for i, (lat, lon) in enumerate(circle_track(n)):
            now[0] = 0.2 * i
            assert pub.publish_state(nav_state(now[0], lat, lon))
            if i % 5 == 0:
                pub.publish_fix(VisionFix(t_s=now[0], ok=True, lat_deg=lat, lon_deg=lon,
                                          cov_neh=np.eye(3) * 16.0, quality=0.7, inliers=90))
        pub.publish_health({"gnss": "ok", "vision": "tracking"}, t_s=now[0])
        pub.publish_event("gnss_lost", "test event", severity="warning", t_s=now[0])
        await pub.stop()
        assert pub.stats.published["state"] == n

    asyncio.run(main())


@pytest.mark.timeout(40)
def test_monitor_once_text_capture_and_exit_codes(broker):
    _publish_track(broker.url, "uav5", 20)
    proc = _monitor("--broker", broker.url, "--once", "--duration", "1")
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    row = next(line for line in out.splitlines() if line.startswith("uav5"))
    assert "offline" in row  # retained status after the clean stop; health retained too
    assert "gnss=ok" in row and "vision=tracking" in row
    proc = _monitor("--broker", broker.url, "--once", "--duration", "0.5", "--vehicle", "nobody")
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 1 and "no vehicle seen yet" in out
    broker.kill()
    proc = _monitor("--broker", broker.url, "--once", "--duration", "0.5")
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 2 and "broker unreachable" in err


CHROMIUM = Path("/usr/bin/chromium")


async def _publish_retained(port: int, topic_name: str, payload: bytes) -> None:
    async with aiomqtt.Client("127.0.0.1", port) as client:
        await client.publish(topic_name, payload, qos=1, retain=True)


@pytest.mark.timeout(60)
def test_web_page_renders_the_track_in_headless_chromium(broker, geotiff, tmp_path):
    if not CHROMIUM.exists():
        pytest.skip("headless Chromium is not installed (apt-get install chromium)")
    n = 40
    proc = _monitor("--broker", broker.url, "--web", "0", "--map", str(geotiff),
                    "--duration", "45")
    try:
        line = proc.stdout.readline()
        assert line.startswith("web monitor on http://127.0.0.1:"), proc.stderr.read()
        base = line.split()[3].rstrip("/")
        # a retained status (no track) tells when the monitor has subscribed
        asyncio.run(_publish_retained(broker.port, "companion/warmup/status", b"online"))
        deadline = time.monotonic() + 10
        while json.loads(_get(base + "/api/fleet")[1])["vehicles"] == {}:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        _publish_track(broker.url, "uav3", n)
        while len(json.loads(_get(base + "/api/fleet")[1])["vehicles"].get("uav3", {}).get(
                "track", [])) < n:
            assert time.monotonic() < deadline + 10
            time.sleep(0.05)
        dom = subprocess.run(
            [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
             "--no-first-run", "--disable-background-networking", "--disable-component-update",
             "--disable-sync", f"--user-data-dir={tmp_path / 'chromium'}",
             "--window-size=1024,768", "--virtual-time-budget=5000", "--dump-dom", base + "/"],
            capture_output=True, text=True, timeout=45,
        ).stdout
    finally:
        proc.kill()
        proc.wait()

    def counter(name: str) -> int:
        start = dom.index(f'id="{name}">') + len(f'id="{name}">')
        return int(dom[start:dom.index("<", start)])

    assert counter("vehicle-count") == 2  # warmup + uav3
    assert counter("points-drawn") == n  # uav3's whole track
    assert counter("fixes-drawn") == n // 5
    assert counter("tiles-drawn") > 0  # the map tiles were fetched and drawn under the track
    assert 'data-vehicle="uav3"' in dom
