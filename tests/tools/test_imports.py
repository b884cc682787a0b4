"""The house keeps its shape: no circle, no upward import, no lazy export, pure nav/vision/sim.

``tools/imports.py`` draws the graph; these tests run it on the package and on small made-up
packages that break each rule, so a rule the checker stopped seeing fails here too.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.tools import TOOLS, load_tool


@pytest.fixture(scope="module")
def imports():
    return load_tool("imports")


def _package(root: Path, files: dict[str, str]) -> Path:
    pkg = root / "companion"
    for rel, text in {"__init__.py": "", **files}.items():
        path = pkg / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return pkg


def test_companion_has_no_circle_upward_import_lazy_export_or_impure_core(imports):
    report = imports.analyse(TOOLS.parent / "companion")
    assert report.circles == []
    assert report.upward == []
    assert report.lazy_exports == []
    assert report.impure == []
    assert report.undeclared == []
    level, package_circles = imports.package_floors(report)
    assert package_circles == []
    # the floors are the house as drawn: the maths at the bottom, the CLI at the top
    assert level["companion.types"] == 0
    assert level["companion.nav"] < level["companion.core"] < level["companion.service"]
    assert level["companion.service"] < level["companion.loopback"] < level["companion.cli"]


def test_tool_prints_the_house_and_exits_zero(imports, capsys):
    assert imports.main([]) == 0
    out = capsys.readouterr().out
    assert "floor  0:" in out and "0 problems" in out


def test_a_circle_is_found_and_shares_one_floor(imports, tmp_path):
    pkg = _package(tmp_path, {"nav/__init__.py": "", "nav/a.py": "from companion.nav import b\n",
                              "nav/b.py": "from companion.nav.a import x\n"})
    report = imports.analyse(pkg)
    assert report.circles == [["companion.nav.a", "companion.nav.b"]]
    assert report.floors["companion.nav.a"] == report.floors["companion.nav.b"]
    assert imports.main(["--root", str(pkg)]) == 1


def test_upward_import_found_also_inside_a_function(imports, tmp_path):
    pkg = _package(tmp_path, {
        "nav/__init__.py": "", "service/__init__.py": "", "service/s.py": "",
        "nav/f.py": "def g():\n    from companion.service.s import thing\n",
    })
    report = imports.analyse(pkg)
    assert [(i.source, i.target, i.lazy) for i in report.upward] == [
        ("companion.nav.f", "companion.service.s", True)]
    # a service importing nav is downward
    assert imports.analyse(_package(tmp_path / "ok", {
        "nav/__init__.py": "", "service/__init__.py": "",
        "service/s.py": "import companion.nav\n"})).upward == []


def test_lazy_export_and_io_in_pure_packages_found(imports, tmp_path):
    pkg = _package(tmp_path, {
        "recorder/__init__.py": "def __getattr__(name):\n    raise AttributeError(name)\n",
        "sim/__init__.py": "", "sim/x.py": "import socket\nfrom companion.recorder import y\n",
    })
    report = imports.analyse(pkg)
    assert report.lazy_exports == ["companion.recorder"]
    assert sorted(t for _, t, _ in report.impure) == ["companion.recorder", "socket"]


def test_a_package_missing_from_the_house_is_reported(imports, tmp_path):
    pkg = _package(tmp_path, {"attic/__init__.py": ""})
    assert imports.analyse(pkg).undeclared == ["companion.attic"]
