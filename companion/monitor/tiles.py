"""Web-map tiles rendered from the vehicle's own GeoTIFF maps: no internet map service.

Standard XYZ tiles (256 px, Web Mercator EPSG:3857, the tiling of OSM "slippy maps") are warped
on demand from every GeoTIFF under a folder (or one file) with rasterio, then encoded as PNG
(transparent outside the map) or JPEG. The web page asks only for tiles inside ``bounds``.
Not thread-safe: the web server calls :meth:`MapTiles.render` from one worker thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.transform import from_bounds
from rasterio.warp import reproject, transform_bounds

TILE_PX = 256
MERCATOR_HALF_M = 20037508.342789244  # pi * 6378137 (EPSG:3857 extent)
MERCATOR = "EPSG:3857"


@dataclass(frozen=True)
class _Source:
    path: Path
    bounds_merc: tuple[float, float, float, float]  # west, south, east, north in metres
    bounds_lonlat: tuple[float, float, float, float]
    pixel_merc_m: float
    bands: tuple[int, ...]
    stretch: tuple[float, float] | None  # (low, high) for non-8-bit imagery, else None


def tile_bounds_merc(z: int, x: int, y: int) -> tuple[float, float, float, float]:
    """(west, south, east, north) of XYZ tile (z, x, y) in EPSG:3857 metres (y grows south)."""
    size_m = 2.0 * MERCATOR_HALF_M / 2**z
    west = -MERCATOR_HALF_M + x * size_m
    north = MERCATOR_HALF_M - y * size_m
    return west, north - size_m, west + size_m, north


class MapTiles:
    """Every GeoTIFF under ``path`` (a file or a folder, searched recursively) as XYZ tiles."""

    def __init__(self, path: str | Path, cache_tiles: int = 1024) -> None:
        root = Path(path)
        if root.is_dir():
            files = sorted(p for p in root.rglob("*") if p.suffix.lower() in (".tif", ".tiff"))
        elif root.is_file():
            files = [root]
        else:
            raise ValueError(f"map {root}: no such file or folder")
        if not files:
            raise ValueError(f"map {root}: no GeoTIFF (.tif/.tiff) found")
        self.path = root
        self._datasets = [rasterio.open(p) for p in files]
        self._sources = [self._describe(ds) for ds in self._datasets]
        self.render = lru_cache(maxsize=cache_tiles)(self._render)

    @staticmethod
    def _describe(ds: rasterio.DatasetReader) -> _Source:
        if ds.crs is None:
            raise ValueError(f"map {ds.name}: no coordinate reference system")
        merc = transform_bounds(ds.crs, MERCATOR, *ds.bounds, densify_pts=21)
        lonlat = transform_bounds(ds.crs, "EPSG:4326", *ds.bounds, densify_pts=21)
        bands = (1, 2, 3) if ds.count >= 3 else (1,)
        stretch = None
        if ds.dtypes[0] != "uint8":  # e.g. 16-bit imagery: a 2-98 % stretch from a thumbnail
            step = max(1, max(ds.width, ds.height) // 512)
            thumb = ds.read(bands, out_shape=(len(bands), ds.height // step, ds.width // step),
                            masked=True)
            valid = thumb.compressed().astype(float)
            if valid.size:
                low, high = np.percentile(valid, [2.0, 98.0])
                stretch = (float(low), float(max(high, low + 1.0)))
        return _Source(Path(ds.name), merc, lonlat, (merc[2] - merc[0]) / ds.width, bands, stretch)

    def info(self) -> dict:
        """Bounds (lon/lat) and the useful zoom range, for the page to fit its first view."""
        west = min(s.bounds_lonlat[0] for s in self._sources)
        south = min(s.bounds_lonlat[1] for s in self._sources)
        east = max(s.bounds_lonlat[2] for s in self._sources)
        north = max(s.bounds_lonlat[3] for s in self._sources)
        finest_m = min(s.pixel_merc_m for s in self._sources)
        native = math.ceil(math.log2(2.0 * MERCATOR_HALF_M / (TILE_PX * finest_m)))
        return {
            "bounds": [west, south, east, north],
            "native_zoom": native,
            "min_zoom": max(0, native - 8),
            "max_zoom": native + 2,
            "tile_size": TILE_PX,
            "files": len(self._sources),
            "name": self.path.name,
        }

    def _render(self, z: int, x: int, y: int, fmt: str = "png") -> bytes | None:
        """One encoded tile, or None where no map covers it (or z/x/y/fmt are out of range)."""
        if not (0 <= z <= 24 and 0 <= x < 2**z and 0 <= y < 2**z and fmt in ("png", "jpg")):
            return None
        west, south, east, north = tile_bounds_merc(z, x, y)
        rgba = np.zeros((4, TILE_PX, TILE_PX), np.uint8)
        dst_transform = from_bounds(west, south, east, north, TILE_PX, TILE_PX)
        tile_m = (east - west) / TILE_PX
        for src, ds in zip(self._sources, self._datasets, strict=True):
            b = src.bounds_merc
            if b[0] >= east or b[2] <= west or b[1] >= north or b[3] <= south:
                continue
            # average when a tile pixel spans several map pixels, else bilinear
            resampling = Resampling.average if tile_m > 1.5 * src.pixel_merc_m else (
                Resampling.bilinear)
            layer = np.zeros((len(src.bands), TILE_PX, TILE_PX), np.float32)
            reproject(
                source=rasterio.band(ds, list(src.bands)), destination=layer,
                dst_transform=dst_transform, dst_crs=MERCATOR, dst_nodata=0.0,
                resampling=resampling,
            )
            covered = np.any(layer > 0, axis=0)
            if src.stretch is not None:
                low, high = src.stretch
                layer = (layer - low) * (255.0 / (high - low))
            pixels = np.clip(layer, 0, 255).astype(np.uint8)
            if pixels.shape[0] == 1:
                pixels = np.repeat(pixels, 3, axis=0)
            rgba[:3, covered] = pixels[:, covered]
            rgba[3, covered] = 255
        if not rgba[3].any():
            return None
        pixels = rgba.transpose(1, 2, 0)  # OpenCV wants rows x columns x channels, BGR order
        if fmt == "png":
            ok, data = cv2.imencode(".png", cv2.cvtColor(pixels, cv2.COLOR_RGBA2BGRA))
        else:
            bgr = cv2.cvtColor(pixels, cv2.COLOR_RGBA2BGR)
            ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 85])
        return data.tobytes() if ok else None

    def close(self) -> None:
        for ds in self._datasets:
            ds.close()
