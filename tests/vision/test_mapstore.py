"""Map store and make_tiles: tiling round trip, index and scan, nodata, geometry, coverage."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin
from support.tools import load_tool

from companion.vision.mapstore import MapStore


@pytest.fixture()
def source_tif(tmp_path):
    """A 3-band 700x500 UTM raster with a nodata corner."""
    rng = np.random.default_rng(3)
    data = rng.integers(1, 255, size=(3, 500, 700), dtype=np.uint8)
    data[:, :100, :150] = 0
    path = tmp_path / "src.tif"
    with rasterio.open(path, "w", driver="GTiff", width=700, height=500, count=3, dtype="uint8",
                       crs="EPSG:32615", transform=from_origin(576000.0, 5189000.0, 2.0, 2.0),
                       nodata=0) as dst:
        dst.write(data)
    return path, data


@pytest.mark.parametrize("use_index", [True, False])
def test_make_tiles_round_trip(tmp_path, source_tif, use_index):
    path, data = source_tif
    out = tmp_path / "tiles"
    index = load_tool("make_tiles").make_tiles(path, out, tile_px=256)
    assert len(index["tiles"]) == 6 and (out / "index.json").is_file()
    if not use_index:
        (out / "index.json").unlink()
    store = MapStore.open(out)
    assert (store.width, store.height) == (700, 500)
    win = store.read(200, 150, 400, 300)
    expect = np.round(data[:, 150:450, 200:600].transpose(1, 2, 0) @ [0.299, 0.587, 0.114])
    assert np.abs(win.image.astype(float) - expect).max() <= 1.0
    assert win.valid.all()
    corner = store.read(0, 0, 200, 120)
    assert not corner.valid[:100, :150].any() and corner.valid[110:, 160:].all()
    rgb = store.read(300, 300, 64, 64, rgb=True)
    np.testing.assert_array_equal(rgb.image, data[:, 300:364, 300:364].transpose(1, 2, 0))
    coarse = store.read(0, 0, 700, 500, dec=4)
    assert coarse.image.shape == (125, 175)
    assert abs(float(coarse.image[60:100, 60:150].mean()) - float(win.image.mean())) < 10


def test_outside_reads_are_invalid_and_geometry(tmp_path, source_tif):
    path, _ = source_tif
    store = MapStore.open(path)
    win = store.read(650, 450, 100, 100)
    assert win.valid[:50, :50].all() and not win.valid[50:, :].any()
    lat, lon = store.pixel_to_latlon(350.0, 250.0)
    assert store.latlon_to_pixel(lat, lon) == pytest.approx((350.0, 250.0), abs=1e-6)
    assert store.gsd_m(lat, lon) == pytest.approx(2.0 / 0.9996, rel=2e-3)  # UTM scale factor
    jac = store.jacobian_px_per_ne(lat, lon)
    assert jac[1, 0] < -0.49 and jac[0, 1] > 0.49  # north is up the rows, east along columns
    assert store.contains(lat, lon)
    assert not store.contains(*store.pixel_to_latlon(20.0, 20.0))  # nodata
    assert not store.contains(lat + 1.0, lon)


def test_shipped_map(naip2020):
    lat, lon = naip2020.pixel_to_latlon(467.0, 361.0)
    assert naip2020.gsd_m(lat, lon) == pytest.approx(5.0, rel=0.01)
    assert naip2020.read(0, 0, naip2020.width, naip2020.height).valid.mean() > 0.99


def test_bad_maps(tmp_path):
    with pytest.raises(FileNotFoundError):
        MapStore.open(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError):
        MapStore.open(tmp_path / "empty")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "index.json").write_text('{"tiles": []}')
    with pytest.raises(ValueError):
        MapStore.open(tmp_path / "broken")


def _tiled_tif(path, blocks: int = 4) -> None:
    """A deflate-compressed, 64 px-tiled 1-band raster of blocks x blocks tiles."""
    size = 64 * blocks
    data = np.random.default_rng(5).integers(1, 255, size=(1, size, size), dtype=np.uint8)
    with rasterio.open(path, "w", driver="GTiff", width=size, height=size, count=1,
                       dtype="uint8", crs="EPSG:32615", tiled=True, blockxsize=64,
                       blockysize=64, compress="deflate",
                       transform=from_origin(576000.0, 5189000.0, 2.0, 2.0)) as dst:
        dst.write(data)


def _spoil(path, offset: int, n: int = 64) -> None:
    raw = bytearray(path.read_bytes())
    raw[offset:offset + n] = bytes(b ^ 0x5A for b in raw[offset:offset + n])
    path.write_bytes(bytes(raw))


def test_truncated_tile_is_refused_at_open_naming_it(tmp_path):
    from companion.vision.mapstore import MapError

    tif = tmp_path / "map.tif"
    _tiled_tif(tif)
    tif.write_bytes(tif.read_bytes()[: tif.stat().st_size * 2 // 3])
    with pytest.raises(MapError, match=r"map tile .*map\.tif is unreadable: .+"):
        MapStore.open(tif)


def test_tile_failing_in_flight_is_logged_once_and_read_as_no_data(tmp_path, caplog):
    """A bit flip in a middle block passes the start check; reads then give no data, one warning
    with GDAL's reason, one count, and none of rasterio's per-read GDAL records."""
    tif = tmp_path / "map.tif"
    _tiled_tif(tif)
    with rasterio.open(tif) as ds:
        offset = int(ds.get_tag_item("BLOCK_OFFSET_1_1", "TIFF", bidx=1))
    _spoil(tif, offset)
    store = MapStore.open(tif)
    caplog.set_level(logging.DEBUG)
    for _ in range(5):
        win = store.read(0, 0, 256, 256)
        assert not win.valid.any()
    assert store.tile_errors == 1 and list(store.bad_tiles) == [tif]
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "map.tif unreadable" in warnings[0].getMessage()
    assert not [r for r in caplog.records if r.name.startswith("rasterio._err")]
