"""A simulated camera on a real autopilot SITL: frames rendered at the simulator's true pose.

The pose comes live from the simulator (ArduPilot SIM_STATE, PX4 SIH HIL_STATE_QUATERNION),
stamped on arrival on the companion clock; a render process (the camera is other hardware: it
must not share the service's interpreter) draws the 2017 image at that pose as ``companion
sim``'s camera does (``companion.sim.camera.render_view``, seeded photometry), and the service
reads the frame stamped at its pose's time. A pose comes only when the renderer is free and
the frame interval has passed, so a slow renderer delivers fewer frames, never stale ones.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import queue
import threading

from companion.loopback.flight import die_with_parent, parent_alive, put_while_parent
from companion.loopback.gcs import Pose
from companion.service.camera import WAIT_SLICE_S
from companion.types import Frame

MIN_RENDER_AGL_M = 5.0  # on the ground the camera sees nothing a matcher could use


def _render(calibration: str, image_dir: str, seed: int, poses: object, out: object) -> None:
    """Render process: one frame per (t, lat, lon, agl, roll, pitch, yaw) request, until
    terminated or its parent is gone (killed: it could not terminate it)."""
    import numpy as np

    from companion.sim.camera import Photometric, render_view
    from companion.vision.camera import load_calibration
    from companion.vision.mapstore import MapStore

    camera = load_calibration(calibration)
    source = MapStore.open(image_dir)
    photometric = Photometric()
    rng = np.random.default_rng(seed + 1000)
    parent = os.getppid()
    die_with_parent(parent)
    while parent_alive(parent):
        try:
            request = poses.get(timeout=1.0)
        except queue.Empty:
            continue
        t_s, lat, lon, agl, roll, pitch, yaw = request
        image = render_view(source, camera, lat, lon, agl, roll, pitch, yaw, photometric, rng)
        if not put_while_parent(out, (t_s, image), parent):
            return


class TruthCamera:
    """Frame source (``read``/``close``) fed by ``on_pose``; build it before any thread starts
    (its render process is forked: spawn would re-run the CLI in the child)."""

    def __init__(self, calibration: str, image_dir: str, ground_amsl_m: float, fps: float,
                 seed: int) -> None:
        ctx = multiprocessing.get_context("fork")
        self._poses = ctx.Queue(maxsize=1)
        self._frames = ctx.Queue(maxsize=2)
        self.process = ctx.Process(target=_render, name="sitl-camera", daemon=True,
                                   args=(calibration, image_dir, seed, self._poses, self._frames))
        self.process.start()
        self.ground_amsl_m = ground_amsl_m
        self.period_s = 1.0 / fps
        self.camera_id = "sim"
        self.rendered = 0
        self._busy = False
        self._next_s = -math.inf
        self._lock = threading.Lock()
        self.closed = threading.Event()

    def on_pose(self, pose: Pose) -> None:
        """A true pose arrived: ask for a frame if one is due and the renderer is free."""
        agl_m = pose.alt_amsl_m - self.ground_amsl_m
        with self._lock:
            if self.closed.is_set() or self._busy or pose.t_s < self._next_s:
                return
            if agl_m < MIN_RENDER_AGL_M:
                return
            self._busy = True
            self._next_s = pose.t_s + self.period_s
        self._poses.put((pose.t_s, pose.lat_deg, pose.lon_deg, agl_m, pose.roll_rad,
                         pose.pitch_rad, pose.yaw_rad))

    def read(self) -> Frame | None:
        """The next frame, stamped at its pose's arrival; None once closed."""
        while not self.closed.is_set():
            try:
                t_s, image = self._frames.get(timeout=WAIT_SLICE_S)
            except queue.Empty:
                continue
            with self._lock:
                self._busy = False
                self.rendered += 1
            return Frame(t_s, image, self.camera_id)
        return None

    def close(self) -> None:
        """Stop rendering: the render process is ended by its id."""
        self.closed.set()
        if self.process.is_alive():
            self.process.terminate()
        self.process.join(timeout=2.0)
