"""Real autopilot SITL processes for the tests: where the binaries are, start, stop.

Binaries come from ``COMPANION_ARDUCOPTER`` / ``COMPANION_PX4`` (a user's own build) or else
``../shared/sitl`` (``/work/shared/sitl/README.md``); a test skips when neither exists. Each
SITL runs in its own temporary folder, in its own process group, and is stopped by its process
id (the group, so PX4's and ArduPilot's children go too) whatever the test's outcome.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

SHARED_SITL = Path(__file__).resolve().parents[2] / ".." / "shared" / "sitl"


def binary(env_var: str, shared_relpath: str) -> Path:
    """The SITL binary named by ``env_var``, else the shared prebuilt one; skip if neither."""
    named = os.environ.get(env_var)
    path = Path(named) if named else SHARED_SITL / shared_relpath
    if not (path.is_file() and os.access(path, os.X_OK)):
        pytest.skip(f"{path} absent (set {env_var} or provide ../shared/sitl)")
    return path.resolve()


def stop_group(proc: subprocess.Popen) -> None:
    """SIGTERM to the process group led by ``proc`` (its own session), SIGKILL if it lingers."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10.0)
    with contextlib.suppress(ProcessLookupError):  # children left behind by a leader that exited
        os.killpg(proc.pid, signal.SIGKILL)


@contextlib.contextmanager
def started(argv: list[str], cwd: Path, env: dict[str, str] | None = None) -> Iterator[Path]:
    """Run ``argv`` in ``cwd`` (niced: two shared cores) with its output in ``cwd/sitl.log``;
    yields that log's path and stops the process group on the way out."""
    log_path = cwd / "sitl.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(["nice", "-n", "5", *argv], cwd=cwd, stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env={**os.environ, **(env or {})}, start_new_session=True)
    try:
        yield log_path
    finally:
        stop_group(proc)


def px4_tree(px4: Path, work: Path) -> tuple[Path, Path]:
    """(px4 binary, etc folder) laid out in ``work`` as PX4's build tree has them.

    PX4's startup script runs its modules as ``px4-NAME`` commands, which must be links to the
    binary; a copy of the tree that lost its links (the shared one holds them as small text
    files) cannot start, so the links are made afresh next to a link to the binary.
    """
    bin_dir = work / "bin"
    bin_dir.mkdir()
    (bin_dir / "px4").symlink_to(px4)
    for entry in px4.parent.iterdir():
        if entry.name.startswith("px4-"):
            target = entry if entry.suffix == ".sh" else Path("px4")
            (bin_dir / entry.name).symlink_to(target)
    etc = px4.parent.parent / "etc"
    if not etc.is_dir():
        pytest.skip(f"{etc} absent (PX4's ROMFS, next to bin/)")
    return bin_dir / "px4", etc
