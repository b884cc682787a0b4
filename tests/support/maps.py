"""Shared fixtures: the shipped sample map, sim source and calibration (no ../shared needed)."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.vision.camera import CameraModel, load_calibration
from companion.vision.mapstore import MapStore

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT / ".." / "shared" / "data"


@pytest.fixture(scope="session")
def naip2020() -> MapStore:
    return MapStore.open(ROOT / "maps" / "naip2020")


@pytest.fixture(scope="session")
def naip2017() -> MapStore:
    return MapStore.open(ROOT / "maps" / "sim" / "naip2017")


@pytest.fixture(scope="session")
def sim_camera() -> CameraModel:
    return load_calibration(ROOT / "maps" / "sim_camera_640x480.yaml")
