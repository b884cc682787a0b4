"""Cut a large georeferenced orthophoto into GeoTIFF tiles with overviews and a JSON index.

    python tools/make_tiles.py SRC.tif OUTDIR [--tile 512] [--bands 1,2,3] [--overviews 2,4,8]
                               [--compress deflate|jpeg] [--quality 85]

Each tile keeps the source CRS and pixel grid, an internal validity mask (from the source's
nodata / alpha / mask) and internal overviews, so ``companion.vision.mapstore.MapStore`` can read
a coarse search window from overviews and a fine window at full resolution. ``OUTDIR/index.json``
lists the tiles and the grid. Tiles with no valid pixel are skipped (a companion's disk is small).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import rasterio
from rasterio.enums import Resampling
from rasterio.windows import Window

from companion.vision.mapstore import INDEX_NAME


def make_tiles(
    src_path: Path,
    out_dir: Path,
    tile_px: int = 512,
    bands: tuple[int, ...] = (1, 2, 3),
    overviews: tuple[int, ...] = (2, 4, 8),
    compress: str = "deflate",
    quality: int = 85,
) -> dict:
    """Write the tiles and ``index.json``; returns the index document."""
    if tile_px < 16 or tile_px % 16:
        raise ValueError("--tile must be a positive multiple of 16")
    out_dir.mkdir(parents=True, exist_ok=True)
    tiles = []
    with rasterio.open(src_path) as src:
        if src.crs is None:
            raise ValueError(f"{src_path} has no CRS")
        bands = tuple(b for b in bands if b <= src.count) or (1,)
        profile = {
            "driver": "GTiff", "dtype": src.dtypes[bands[0] - 1], "count": len(bands),
            "crs": src.crs, "tiled": True, "blockxsize": min(256, tile_px),
            "blockysize": min(256, tile_px), "compress": compress,
        }
        if compress == "jpeg":
            profile.update(jpeg_quality=quality, photometric="ycbcr" if len(bands) == 3 else None)
            profile = {k: v for k, v in profile.items() if v is not None}
        for row_off in range(0, src.height, tile_px):
            for col_off in range(0, src.width, tile_px):
                win = Window(col_off, row_off, min(tile_px, src.width - col_off),
                             min(tile_px, src.height - row_off))
                mask = src.dataset_mask(window=win)
                if not mask.any():
                    continue
                name = f"tile_r{row_off // tile_px:04d}_c{col_off // tile_px:04d}.tif"
                prof = dict(profile, width=int(win.width), height=int(win.height),
                            transform=src.window_transform(win))
                with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True):
                    with rasterio.open(out_dir / name, "w", **prof) as dst:
                        dst.write(src.read(bands, window=win))
                        dst.write_mask(mask)
                        levels = [f for f in overviews if min(win.width, win.height) // f >= 8]
                        if levels:
                            dst.build_overviews(levels, Resampling.average)
                tiles.append({"path": name, "col_off": col_off, "row_off": row_off,
                              "width": int(win.width), "height": int(win.height)})
        index = {
            "crs": src.crs.to_wkt(), "transform": list(src.transform)[:6],
            "width": src.width, "height": src.height, "source": src_path.name,
            "tile_px": tile_px, "tiles": tiles,
        }
    (out_dir / INDEX_NAME).write_text(json.dumps(index, indent=1) + "\n")
    return index


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path, help="source GeoTIFF (any CRS)")
    ap.add_argument("out_dir", type=Path, help="output folder for tiles and index.json")
    ap.add_argument("--tile", type=int, default=512, help="tile size in pixels (multiple of 16)")
    ap.add_argument("--bands", default="1,2,3", help="source bands to keep, e.g. 1,2,3")
    ap.add_argument("--overviews", default="2,4,8", help="overview factors")
    ap.add_argument("--compress", choices=("deflate", "jpeg"), default="deflate")
    ap.add_argument("--quality", type=int, default=85, help="JPEG quality")
    args = ap.parse_args(argv)
    try:
        index = make_tiles(
            args.src, args.out_dir, args.tile,
            tuple(int(b) for b in args.bands.split(",")),
            tuple(int(f) for f in args.overviews.split(",") if f),
            args.compress, args.quality,
        )
    except (OSError, ValueError, rasterio.RasterioIOError) as exc:
        print(f"make_tiles: {exc}", file=sys.stderr)
        return 1
    print(f"{len(index['tiles'])} tiles -> {args.out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
