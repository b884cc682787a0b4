"""Replaying recordings: exactly from the pipeline events, or from the raw MAVLink bytes.

Exact path (``replay_recording``): the recorded pipeline events go, in their recorded order,
through a fresh ``Pipeline`` built from the configuration in the META record, and the state is
taken at every recorded NAV_STATE record, i.e. after the same input as when it was recorded.
``Pipeline.state()`` has no effect on the filter (``NavFilter.state()`` only re-sets the
integrity clock to the filter's own time) except the divergence reset, which the live pipeline
recorded as a ``reset`` event; so the replayed states are bit-identical to the recorded ones.
``check_replay`` proves it for a given recording.

Raw path (``decode_raw``/``replay_raw``): every received message goes through
``MavlinkLink``'s own ``_handle`` with its recorded receive time as the clock, the link's
timeouts run at those times, and our sent TIMESYNC requests (MAV_TX records) are remembered
as the live link remembered them, so the time-sync fit sees the same exchanges at the same
times: the decoded IMU/GNSS/attitude items are bit-identical to the recorded pipeline events
(``tests/recorder/test_service_recording.py`` checks this). The raw bytes do not hold the
vision fixes nor the pipeline's own resets; ``raw_events`` puts the recorded ones back at the
place in the link's stream where the live pipeline got them, so a raw replay is exact too as
long as the link decodes as it did live and nothing was dropped between link and loop.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from companion.config import section_from_dict
from companion.core.initializer import InitConfig
from companion.core.pipeline import Pipeline, PipelineOptions
from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import AutopilotAttitude
from companion.mavlink.link import LinkEvent, LinkItem
from companion.mavlink.offline import OfflineLink
from companion.mavlink.options import LinkOptions
from companion.nav.earth import horizontal_distance_m
from companion.nav.params import NavParams
from companion.recorder.format import (
    EVENT_TYPES,
    FormatError,
    RawMavlink,
    RecordType,
    same_state,
)
from companion.replay.reader import Damage, RecordingReader
from companion.types import BaroSample, Event, GnssFix, ImuSample, NavState

PIPELINE_TYPES = (*EVENT_TYPES.values(), RecordType.EV_VISION)  # EV_VISION: older files


# ----- configuration in META (written by companion.recorder.meta) --------------------------------
def pipeline_from_meta(meta: dict[str, Any]) -> Pipeline:
    """A fresh, non-recording pipeline configured as the recorded one was."""
    try:
        p = meta["pipeline"]
        params = NavParams.from_dict(p["nav"])
        init_cfg = section_from_dict("init", InitConfig, p["init"])
        known = {f.name for f in fields(PipelineOptions)} - {"record"}
        # options a later version dropped (ground_height_m before 0.2) are ignored
        options = PipelineOptions(**{k: v for k, v in p["options"].items() if k in known},
                                  record=False)
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(f"META record has no usable pipeline configuration ({exc})") from exc
    return Pipeline(params, init_cfg, options)


# ----- exact replay -----------------------------------------------------------------------------
def apply_event(pipeline: Pipeline, ev: Event) -> None:
    """``Pipeline.apply``, with an unknown kind reported as a damaged recording."""
    try:
        pipeline.apply(ev)
    except ValueError as exc:
        raise FormatError(str(exc)) from exc


def _replay(reader: RecordingReader, pipeline: Pipeline | None
            ) -> Iterator[tuple[NavState, NavState | None]]:
    """(recorded state, replayed state or None) at every NAV_STATE record."""
    if pipeline is None:
        pipeline = pipeline_from_meta(reader.meta())
    for rec in reader.records((*PIPELINE_TYPES, RecordType.NAV_STATE)):
        if rec.type == RecordType.NAV_STATE:
            yield rec.payload, pipeline.state()
        else:
            apply_event(pipeline, rec.payload)


def replay_recording(path: str | Path, pipeline: Pipeline | None = None) -> list[NavState]:
    """Re-run the pipeline on a recording; its states where the recording has one.

    ``pipeline`` defaults to one built from the recording's META (the recorded configuration);
    pass another (e.g. vision off, other tuning) to see what it would have done. A recorded
    state at which the replayed pipeline is not navigating is left out.
    """
    reader = RecordingReader(path)
    return [s for _, s in _replay(reader, pipeline) if s is not None]


@dataclass
class ReplayCheck:
    """Whether a recording replays to its recorded estimates, bit for bit."""

    states: int = 0
    identical: int = 0
    first_mismatch_t_s: float = math.nan
    max_horizontal_diff_m: float = 0.0
    damage: Damage = field(default_factory=Damage)

    @property
    def exact(self) -> bool:
        return self.states > 0 and self.identical == self.states


def check_replay(path: str | Path) -> ReplayCheck:
    """Replay with the recorded configuration and compare every recorded state."""
    reader = RecordingReader(path)
    out = ReplayCheck(damage=reader.damage)
    for recorded, replayed in _replay(reader, None):
        out.states += 1
        if replayed is not None and same_state(recorded, replayed):
            out.identical += 1
            continue
        if math.isnan(out.first_mismatch_t_s):
            out.first_mismatch_t_s = recorded.t_s
        if replayed is None:
            out.max_horizontal_diff_m = math.inf
            continue
        out.max_horizontal_diff_m = max(out.max_horizontal_diff_m,
                                        horizontal_diff_m(replayed, recorded))
    return out


def horizontal_diff_m(a: NavState, b: NavState) -> float:
    """Horizontal distance between two states' positions (m)."""
    return horizontal_distance_m(a.lat_deg, a.lon_deg, b.lat_deg, b.lon_deg, b.height_m)


def recorded_states(path: str | Path) -> list[NavState]:
    """The NavStates as the service output them (at the recorder's state rate)."""
    return [r.payload for r in RecordingReader(path).records((RecordType.NAV_STATE,))]


def pipeline_events(path: str | Path) -> Iterator[Event]:
    """The recorded pipeline inputs in order (``companion.core.pipeline.replay`` takes them)."""
    for rec in RecordingReader(path).records(PIPELINE_TYPES):
        yield rec.payload


# ----- raw MAVLink path -------------------------------------------------------------------------
def link_options_from_meta(meta: dict[str, Any]) -> LinkOptions:
    """The link settings recorded in META (``"link"``: the ``[link]`` section), else defaults."""
    try:
        return section_from_dict("link", LinkOptions, meta.get("link", {}))
    except ValueError as exc:
        raise FormatError(f"META record has unusable link settings ({exc})") from exc


def decode_raw(path: str | Path, options: LinkOptions | None = None
               ) -> list[tuple[float, LinkItem]]:
    """(receive time, item) for every item the link decodes from the recorded raw bytes.

    ``options`` defaults to the recorded ``[link]`` settings (the geoid undulation, IMU limits
    and time-sync settings change what is decoded).
    """
    reader = RecordingReader(path)
    return decode_raw_records((rec.payload for rec in reader.records(
        (RecordType.MAV_RX, RecordType.MAV_TX))), options or link_options_from_meta(reader.meta()))


def decode_raw_records(raws: Iterable[RawMavlink], options: LinkOptions
                       ) -> list[tuple[float, LinkItem]]:
    """The link's items from recorded MAVLink bytes in recorded order: received messages are
    decoded at their receive times (with the link's timers run in between, for link-loss
    timeouts at the live times), our own sent TIMESYNC requests make their replies believable."""
    link = OfflineLink(options, housekeeping=True)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    for raw in raws:
        for msg in parser.parse_buffer(raw.data) or ():
            if raw.rx:
                link.receive(msg, raw.t_s)
            elif msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
                link.sent_timesync(msg.ts1)
    return link.items


def link_item_event(item: LinkItem) -> Event | None:
    """The pipeline event the service makes of a link item (``Service._consume_link``)."""
    if isinstance(item, ImuSample):
        return Event("imu", item)
    if isinstance(item, GnssFix):
        return Event("gnss", item)
    if isinstance(item, AutopilotAttitude):
        return Event("attitude", (item.t_s, item.euler_rad))
    if isinstance(item, BaroSample):
        return Event("baro", (item.t_s, item.alt_m))
    if isinstance(item, LinkEvent) and item.kind == "reboot":
        return Event("reset", "autopilot_reboot")
    return None


def _is_link_event(ev: Event) -> bool:
    """Whether the live pipeline got this event from the link (so the raw bytes hold it);
    the others are vision fixes and the service's and pipeline's own decisions."""
    return ev.kind in ("imu", "gnss", "attitude", "baro") or (
        ev.kind == "reset" and ev.payload == "autopilot_reboot")


def _raw_inputs(reader: RecordingReader
                ) -> tuple[deque[tuple[float, int, Event]], list[RawMavlink], list[float]]:
    """One pass over a recording for the raw path: the vision fixes and the pipeline's own
    resets, each anchored where the live pipeline got it (t_s of the IMU sample before it,
    number of other link events since that sample); the raw MAVLink records; the recorded
    state times."""
    extras: deque[tuple[float, int, Event]] = deque()
    raws: list[RawMavlink] = []
    state_times_s: list[float] = []
    imu_t_s, since = -math.inf, 0
    for rec in reader.records((*PIPELINE_TYPES, RecordType.MAV_RX, RecordType.MAV_TX,
                               RecordType.NAV_STATE)):
        if rec.type in (RecordType.MAV_RX, RecordType.MAV_TX):
            raws.append(rec.payload)
        elif rec.type == RecordType.NAV_STATE:
            state_times_s.append(rec.payload.t_s)
        elif rec.payload.kind == "imu":
            imu_t_s, since = rec.payload.payload.t_s, 0
        elif _is_link_event(rec.payload):
            since += 1
        else:
            extras.append((imu_t_s, since, rec.payload))
    return extras, raws, state_times_s


def _events_from_raw(extras: deque[tuple[float, int, Event]], raws: list[RawMavlink],
                     options: LinkOptions) -> list[Event]:
    """The decoded link events with the anchored extras put back in their places."""
    out: list[Event] = []
    imu_t_s, since = -math.inf, 0

    def put_due(overdue_before_s: float = -math.inf) -> None:
        while extras and (extras[0][0] < overdue_before_s
                          or (extras[0][0], extras[0][1]) <= (imu_t_s, since)):
            out.append(extras.popleft()[2])

    put_due()
    for _, item in decode_raw_records(raws, options):
        ev = link_item_event(item)
        if ev is None:
            continue
        if ev.kind == "imu":
            put_due(overdue_before_s=ev.payload.t_s)
            imu_t_s, since = ev.payload.t_s, 0
        else:
            since += 1
        out.append(ev)
        put_due()
    out.extend(ev for _, _, ev in extras)
    return out


def raw_events(path: str | Path, options: LinkOptions | None = None) -> list[Event]:
    """Pipeline events from the raw bytes, with the recorded vision fixes and divergence
    resets (which are not in the bytes) put back where the live pipeline got them.

    The place is found from the recorded event stream by the IMU time before each of them, so
    it is exact when the link decodes the bytes as it did live, and still the nearest place
    when it does not (a changed decoder: the point of this path).
    """
    reader = RecordingReader(path)
    extras, raws, _ = _raw_inputs(reader)
    return _events_from_raw(extras, raws, options or link_options_from_meta(reader.meta()))


def replay_raw(path: str | Path, pipeline: Pipeline | None = None,
               options: LinkOptions | None = None,
               state_times_s: Iterable[float] | None = None) -> list[NavState]:
    """Re-run the pipeline from the raw bytes; states at the recorded state times (IMU time).
    The recording is read once."""
    reader = RecordingReader(path)
    meta = reader.meta()
    if pipeline is None:
        pipeline = pipeline_from_meta(meta)
    extras, raws, recorded_times_s = _raw_inputs(reader)
    wanted = iter(sorted(recorded_times_s if state_times_s is None else state_times_s))
    next_t = next(wanted, math.inf)
    out: list[NavState] = []
    for ev in _events_from_raw(extras, raws, options or link_options_from_meta(meta)):
        apply_event(pipeline, ev)
        if ev.kind != "imu":
            continue
        while ev.payload.t_s >= next_t:
            nav = pipeline.state() if ev.payload.t_s == next_t else None
            if nav is not None:
                out.append(nav)
            next_t = next(wanted, math.inf)
    return out
