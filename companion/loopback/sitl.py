"""Real autopilot SITL processes: where the binaries are, free instances, start, stop.

Binaries come from ``COMPANION_ARDUCOPTER`` / ``COMPANION_PX4`` (a user's own build), a path
given by the caller, or else ``../shared/sitl`` next to the checkout (its README describes
them). Each SITL runs in its own folder, in its own process group, and is stopped by its
process id (the whole group, so PX4's and ArduPilot's children go too) whatever happens.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
from collections.abc import Iterator
from pathlib import Path

SHARED_SITL = Path(__file__).resolve().parents[2] / ".." / "shared" / "sitl"


class SitlUnavailable(RuntimeError):
    """A SITL binary, its files or a free instance is missing."""


def binary(env_var: str, shared_relpath: str, given: str | None = None) -> Path:
    """``given``, else the binary named by ``env_var``, else the shared prebuilt one."""
    named = given or os.environ.get(env_var)
    path = Path(named) if named else SHARED_SITL / shared_relpath
    if not (path.is_file() and os.access(path, os.X_OK)):
        raise SitlUnavailable(f"{path} absent or not executable (set {env_var} or provide "
                              "../shared/sitl)")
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
    """Run ``argv`` in ``cwd`` (niced: the simulator must not starve companion) with its output
    in ``cwd/sitl.log``; yields that log's path and stops the process group on the way out."""
    log_path = cwd / "sitl.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(["nice", "-n", "5", *argv], cwd=cwd, stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env={**os.environ, **(env or {})}, start_new_session=True)
    try:
        yield log_path
    finally:
        stop_group(proc)


def _free(ports: list[tuple[int, int]]) -> bool:
    """Whether every (socket type, port) can be bound on 127.0.0.1 now."""
    with contextlib.ExitStack() as stack:
        for kind, port in ports:
            s = stack.enter_context(socket.socket(socket.AF_INET, kind))
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def free_ardupilot_instance() -> int:
    """An ArduPilot instance ``-I i`` whose SERIAL0 TCP port (5760 + 10 i) is free."""
    for i in range(1, 10):
        if _free([(socket.SOCK_STREAM, 5760 + 10 * i)]):
            return i
    raise SitlUnavailable("no free ArduPilot SITL instance ports")


def ardupilot_argv(sitl: Path, model: str, parm_name: str, params: dict[str, float],
                   work: Path, instance: int, home: str, serial1: str) -> list[str]:
    """ArduPilot SITL's command line: real time, its ``model``, the parameter file beside the
    binary (``parm_name``, ArduPilot's autotest defaults) plus ``params`` written to ``work``,
    instance ``-I instance``, ``home`` (LAT,LON,ALT_M,HEADING_DEG), SERIAL1 on ``serial1``."""
    extra = work / "companion.parm"
    extra.write_text("".join(f"{k} {v}\n" for k, v in params.items()))
    parms = sitl.parent / parm_name
    defaults = f"{parms},{extra}" if parms.is_file() else str(extra)
    return [str(sitl), "--model", model, "--speedup", "1", "--defaults", defaults,
            "-I", str(instance), "--home", home, "--serial1", serial1]


def free_px4_instance() -> int:
    """A PX4 instance whose onboard port (14540 + i) and GCS port (18570 + i) are free."""
    for i in range(1, 10):
        if _free([(socket.SOCK_DGRAM, 14540 + i), (socket.SOCK_DGRAM, 18570 + i)]):
            return i
    raise SitlUnavailable("no free PX4 SITL instance ports")


def px4_tree(px4: Path, work: Path) -> tuple[Path, Path]:
    """(px4 binary, etc folder) laid out in ``work`` as PX4's build tree has them.

    PX4's startup script runs its modules as ``px4-NAME`` commands, which must be links to the
    binary; a copy of the tree that lost its links (the shared one holds them as small text
    files) cannot start, so the links are made afresh next to a link to the binary.
    """
    etc = px4.parent.parent / "etc"
    if not etc.is_dir():
        raise SitlUnavailable(f"{etc} absent (PX4's ROMFS, next to bin/)")
    bin_dir = work / "bin"
    bin_dir.mkdir()
    (bin_dir / "px4").symlink_to(px4)
    for entry in px4.parent.iterdir():
        if entry.name.startswith("px4-"):
            target = entry if entry.suffix == ".sh" else Path("px4")
            (bin_dir / entry.name).symlink_to(target)
    return bin_dir / "px4", etc
