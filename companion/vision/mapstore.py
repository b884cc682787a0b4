"""Georeferenced map tiles on disk: coverage, lat/lon <-> map pixel, windowed reads.

A map is one GeoTIFF or a folder of GeoTIFF tiles on one pixel grid (any projected or
geographic CRS). A folder carries ``index.json`` (written by ``tools/make_tiles.py``); without
one it is indexed by scanning the tiles' bounds. Reads are windowed and decimated by powers of
two, which GDAL serves from the tiles' overviews, so a coarse search never decodes full
resolution. Nodata, alpha bands and internal masks are all honoured through GDAL's dataset mask.

A damaged tile must neither stop the flight nor flood the log: ``verify`` reads each tile's
header, its first and last block and its coarsest overview at start (a truncated copy fails
there, with the tile and GDAL's reason); a tile that fails later (a flipped bit in the middle)
is logged once with its reason, counted in ``tile_errors`` and read as no map data from then on.
GDAL's own per-read error messages are kept out of the log: the reason is taken from the error.

Pixel coordinates here follow OpenCV: pixel ``(col, row)`` has its centre at integer values
(rasterio's affine puts the centre at ``+0.5``).
"""

from __future__ import annotations

import json
import logging
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rasterio
from pyproj import CRS, Transformer
from rasterio.enums import Resampling
from rasterio.errors import RasterioError
from rasterio.transform import Affine
from rasterio.windows import Window

from companion.nav.earth import radii_m

INDEX_NAME = "index.json"
log = logging.getLogger(__name__)
# rasterio re-logs every GDAL error of a failed read at INFO (several lines per read, per frame);
# the one reason that matters is read from the exception and logged once per tile.
logging.getLogger("rasterio._err").setLevel(logging.WARNING)


class MapError(ValueError):
    """A map tile that cannot be read: the message names the tile and GDAL's reason."""


def gdal_reason(exc: BaseException) -> str:
    """The innermost message of a rasterio error chain (GDAL's own words, e.g. a decoder's)."""
    while exc.__cause__ is not None:
        exc = exc.__cause__
    return str(exc).strip() or type(exc).__name__


@dataclass(frozen=True)
class TileInfo:
    """One tile's file and its place on the map's level-0 pixel grid."""

    path: Path
    col_off: int
    row_off: int
    width: int
    height: int


@dataclass(frozen=True)
class MapWindow:
    """A decimated window: ``image`` (uint8, gray HxW or RGB HxWx3) and ``valid`` (bool HxW).

    Window pixel ``(j, i)`` is level-0 pixel ``(col0 + j*dec + (dec-1)/2, row0 + i*dec + ...)``
    (centre convention), i.e. see :meth:`to_level0`.
    """

    image: np.ndarray
    valid: np.ndarray
    col0: int
    row0: int
    dec: int

    def to_level0(self, j: np.ndarray | float, i: np.ndarray | float) -> tuple:
        """Level-0 pixel coordinates of window pixel coordinates (centre convention)."""
        off = (self.dec - 1) / 2.0
        col = self.col0 + np.asarray(j) * self.dec + off
        return col, self.row0 + np.asarray(i) * self.dec + off

    def from_level0(self, col: np.ndarray | float, row: np.ndarray | float) -> tuple:
        """Window pixel coordinates of level-0 pixel coordinates."""
        off = (self.dec - 1) / 2.0
        j = (np.asarray(col) - self.col0 - off) / self.dec
        return j, (np.asarray(row) - self.row0 - off) / self.dec


class MapStore:
    """Read-only access to a tiled, georeferenced orthophoto; see the module docstring."""

    def __init__(
        self,
        crs: CRS,
        transform: Affine,
        width: int,
        height: int,
        tiles: list[TileInfo],
        cache_tiles: int = 48,
    ) -> None:
        if not tiles:
            raise ValueError("a map needs at least one tile")
        self.crs = crs
        self.transform = transform
        self.width = width
        self.height = height
        self.tiles = tiles
        self._to_map = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
        self._to_geo = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
        self._inv = ~transform
        self._cache: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._cache_tiles = cache_tiles
        self.bad_tiles: dict[Path, str] = {}  # tile -> why it reads as no data
        self.tile_errors = 0  # failed tile reads (each bad tile fails once, then is skipped)

    # --- opening ---------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | Path) -> MapStore:
        """Open a GeoTIFF file or a tile folder (``index.json`` if present, else a bounds scan),
        its tiles checked by ``verify``."""
        store = cls._open(Path(path))
        store.verify()
        return store

    @classmethod
    def _open(cls, path: Path) -> MapStore:
        if path.is_file():
            return cls._from_files([path], path.parent)
        if not path.is_dir():
            raise FileNotFoundError(f"map not found: {path}")
        index = path / INDEX_NAME
        if index.is_file():
            return cls._from_index(index)
        files = sorted(p for p in path.rglob("*") if p.suffix.lower() in (".tif", ".tiff"))
        if not files:
            raise FileNotFoundError(f"no GeoTIFF tiles under {path}")
        return cls._from_files(files, path)

    @classmethod
    def _from_index(cls, index: Path) -> MapStore:
        try:
            doc = json.loads(index.read_text())
            tiles = [
                TileInfo(index.parent / t["path"], int(t["col_off"]), int(t["row_off"]),
                         int(t["width"]), int(t["height"]))
                for t in doc["tiles"]
            ]
            return cls(CRS.from_user_input(doc["crs"]), Affine(*doc["transform"][:6]),
                       int(doc["width"]), int(doc["height"]), tiles)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed map index {index}: {exc}") from exc

    @classmethod
    def _from_files(cls, files: list[Path], root: Path) -> MapStore:
        """Index tiles by their bounds; they must share the CRS and the pixel grid."""
        metas = []
        for f in files:
            try:
                with rasterio.open(f) as ds:
                    metas.append((f, ds.crs, ds.transform, ds.width, ds.height))
            except RasterioError as exc:
                raise MapError(f"map tile {f} is unreadable: {gdal_reason(exc)}") from None
            if metas[-1][1] is None:
                raise ValueError(f"{f} has no CRS: not a georeferenced map")
            if metas[-1][2].b != 0 or metas[-1][2].d != 0:
                raise ValueError(f"{f}: rotated geotransforms are not supported")
        crs0, t0 = metas[0][1], metas[0][2]
        left = min(m[2].c for m in metas)
        top = max(m[2].f for m in metas) if t0.e < 0 else min(m[2].f for m in metas)
        grid = Affine(t0.a, 0.0, left, 0.0, t0.e, top)
        inv = ~grid
        tiles, width, height = [], 0, 0
        for f, crs, t, w, h in metas:
            if crs != crs0 or not (math.isclose(t.a, t0.a) and math.isclose(t.e, t0.e)):
                raise ValueError(f"{f}: tiles must share one CRS and pixel size ({root})")
            c, r = inv @ (t.c, t.f)
            if abs(c - round(c)) > 1e-3 or abs(r - round(r)) > 1e-3:
                raise ValueError(f"{f}: tile is not aligned to the map's pixel grid")
            tiles.append(TileInfo(f, round(c), round(r), w, h))
            width, height = max(width, round(c) + w), max(height, round(r) + h)
        return cls(CRS.from_user_input(crs0), grid, width, height, tiles)

    def verify(self) -> None:
        """Raise ``MapError`` for the first tile whose header, first or last block or coarsest
        overview cannot be decoded (a missing or truncated file); cheap whatever the map's size.
        """
        for tile in self.tiles:
            try:
                with rasterio.open(tile.path) as ds:
                    rows, cols = ds.block_shapes[0]
                    for col, row in ((0, 0), (ds.width - 1, ds.height - 1)):
                        c0, r0 = col - col % cols, row - row % rows
                        ds.read(1, window=Window(c0, r0, min(cols, ds.width - c0),
                                                 min(rows, ds.height - r0)))
                    if ds.overviews(1):  # decoded from the coarsest overview alone
                        dec = ds.overviews(1)[-1]
                        ds.read(1, out_shape=(-(-ds.height // dec), -(-ds.width // dec)))
            except RasterioError as exc:
                raise MapError(f"map tile {tile.path} is unreadable: {gdal_reason(exc)}") from None

    # --- geometry --------------------------------------------------------------------------

    def latlon_to_pixel(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """Level-0 (col, row), centre convention, of a WGS-84 point."""
        x, y = self._to_map.transform(lon_deg, lat_deg)
        c, r = self._inv @ (x, y)
        return c - 0.5, r - 0.5

    def pixel_to_latlon(self, col: float, row: float) -> tuple[float, float]:
        """WGS-84 (lat, lon) of a level-0 pixel position (centre convention)."""
        x, y = self.transform @ (col + 0.5, row + 0.5)
        lon, lat = self._to_geo.transform(x, y)
        return float(lat), float(lon)

    def jacobian_px_per_ne(self, lat_deg: float, lon_deg: float) -> np.ndarray:
        """2x2 d(col, row)/d(north_m, east_m) at a point: the local map-grid metric.

        Numerical, so it carries grid convergence and scale factor of any CRS.
        """
        r_n, r_e = radii_m(math.radians(lat_deg))
        step_m = 10.0
        dlat = math.degrees(step_m / r_n)
        dlon = math.degrees(step_m / (r_e * math.cos(math.radians(lat_deg))))
        c0 = np.array(self.latlon_to_pixel(lat_deg, lon_deg))
        cn = np.array(self.latlon_to_pixel(lat_deg + dlat, lon_deg))
        ce = np.array(self.latlon_to_pixel(lat_deg, lon_deg + dlon))
        return np.column_stack([(cn - c0) / step_m, (ce - c0) / step_m])

    def gsd_m(self, lat_deg: float, lon_deg: float) -> float:
        """Ground size of one level-0 pixel (m), geometric mean of the two axes."""
        return 1.0 / math.sqrt(abs(np.linalg.det(self.jacobian_px_per_ne(lat_deg, lon_deg))))

    def contains(self, lat_deg: float, lon_deg: float) -> bool:
        """Whether a point is inside the map's grid and on valid (not nodata) data."""
        c, r = self.latlon_to_pixel(lat_deg, lon_deg)
        if not (0 <= c < self.width and 0 <= r < self.height):
            return False
        win = self.read(math.floor(c), math.floor(r), 1, 1)
        return bool(win.valid[0, 0])

    # --- reading ---------------------------------------------------------------------------

    def read(
        self, col0: int, row0: int, width: int, height: int, dec: int = 1, rgb: bool = False
    ) -> MapWindow:
        """A window of the map at 1/``dec`` resolution; outside the map it is ``valid=False``.

        ``col0``/``row0`` are snapped down to multiples of ``dec`` so decimated pixels of
        different tiles share one grid; the window returned carries the snapped origin.
        """
        if dec < 1 or dec & (dec - 1):
            raise ValueError(f"decimation must be a power of two, got {dec}")
        col0 -= col0 % dec
        row0 -= row0 % dec
        out_w, out_h = max(1, -(-width // dec)), max(1, -(-height // dec))
        shape = (out_h, out_w, 3) if rgb else (out_h, out_w)
        image = np.zeros(shape, np.uint8)
        valid = np.zeros((out_h, out_w), bool)
        c1, r1 = col0 + out_w * dec, row0 + out_h * dec
        for tile in self.tiles:
            ic0, ir0 = max(col0, tile.col_off), max(row0, tile.row_off)
            ic1 = min(c1, tile.col_off + tile.width)
            ir1 = min(r1, tile.row_off + tile.height)
            if ic0 >= ic1 or ir0 >= ir1:
                continue
            timg, tvalid = self._tile(tile, dec, rgb)
            tj0, ti0 = (ic0 - tile.col_off) // dec, (ir0 - tile.row_off) // dec
            oj0, oi0 = (ic0 - col0) // dec, (ir0 - row0) // dec
            nj = min(-(-(ic1 - ic0) // dec), timg.shape[1] - tj0, out_w - oj0)
            ni = min(-(-(ir1 - ir0) // dec), timg.shape[0] - ti0, out_h - oi0)
            image[oi0:oi0 + ni, oj0:oj0 + nj] = timg[ti0:ti0 + ni, tj0:tj0 + nj]
            valid[oi0:oi0 + ni, oj0:oj0 + nj] = tvalid[ti0:ti0 + ni, tj0:tj0 + nj]
        return MapWindow(image, valid, col0, row0, dec)

    def _tile(self, tile: TileInfo, dec: int, rgb: bool) -> tuple[np.ndarray, np.ndarray]:
        """A whole tile decoded at 1/``dec`` (gray or RGB) with its validity, LRU-cached."""
        key = (tile.path, dec, rgb)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        out_h, out_w = -(-tile.height // dec), -(-tile.width // dec)
        if tile.path in self.bad_tiles:
            return self._no_data(key, out_h, out_w, rgb)
        try:
            with rasterio.open(tile.path) as ds:
                bands = [1, 2, 3] if ds.count >= 3 else [1]
                data = ds.read(bands, out_shape=(len(bands), out_h, out_w),
                               resampling=Resampling.average)
                mask = ds.dataset_mask(out_shape=(out_h, out_w), resampling=Resampling.nearest)
        except RasterioError as exc:
            self.tile_errors += 1
            self.bad_tiles[tile.path] = gdal_reason(exc)
            log.warning("map tile %s unreadable (%s): read as no map data from now on",
                        tile.path, self.bad_tiles[tile.path])
            return self._no_data(key, out_h, out_w, rgb)
        if data.dtype != np.uint8:
            data = _to_uint8(data)
        img = np.ascontiguousarray(np.moveaxis(data, 0, -1))
        if len(bands) == 1:
            img = img[..., 0]
            if rgb:
                img = np.repeat(img[..., None], 3, axis=2)
        elif not rgb:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        return self._remember(key, (img, mask > 0))

    def _no_data(self, key: tuple, out_h: int, out_w: int, rgb: bool
                 ) -> tuple[np.ndarray, np.ndarray]:
        shape = (out_h, out_w, 3) if rgb else (out_h, out_w)
        return self._remember(key, (np.zeros(shape, np.uint8), np.zeros((out_h, out_w), bool)))

    def _remember(self, key: tuple, entry: tuple[np.ndarray, np.ndarray]
                  ) -> tuple[np.ndarray, np.ndarray]:
        self._cache[key] = entry
        if len(self._cache) > self._cache_tiles:
            self._cache.popitem(last=False)
        return entry


def _to_uint8(data: np.ndarray) -> np.ndarray:
    """Stretch a non-8-bit raster to uint8 by its 0.5-99.5 percentiles (for matching only)."""
    lo, hi = np.percentile(data, [0.5, 99.5])
    scaled = (data.astype(np.float32) - lo) * (255.0 / max(hi - lo, 1e-9))
    return np.clip(scaled, 0, 255).astype(np.uint8)
