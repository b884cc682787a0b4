"""Every file under maps/ and config/ goes into a wheel, and ``shipped`` finds the source copy."""

from __future__ import annotations

import tomllib
from pathlib import Path

from companion.shipped import SOURCE_ROOT, shipped

ROOT = Path(__file__).resolve().parents[2]


def test_data_files_cover_maps_and_config():
    data_files = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "data-files"]
    packed = {}
    for target, patterns in data_files.items():
        assert target.startswith("share/companion/")
        for pattern in patterns:
            for path in ROOT.glob(pattern):
                packed[path.relative_to(ROOT)] = Path(target) / path.name
    wanted = [p.relative_to(ROOT) for folder in ("maps", "config")
              for p in (ROOT / folder).rglob("*") if p.is_file()]
    assert wanted and sorted(wanted) == sorted(packed)
    for source, target in packed.items():  # the installed tree mirrors the source tree
        assert target == Path("share/companion") / source


def test_shipped_finds_the_source_tree():
    assert SOURCE_ROOT == ROOT
    assert shipped("maps", "naip2020", "index.json").is_file()
    assert shipped("config", "sim_camera_320x240.yaml").is_file()
    assert shipped("maps", "no-such-map") == ROOT / "maps" / "no-such-map"
