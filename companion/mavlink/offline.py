"""The live link's decoding without a connection: what ``MavlinkLink`` makes of logged messages.

Log readers (tlog) and the recorder's raw-bytes replay feed it messages with their logged arrival
times; it decodes, maps autopilot time and watches reboots exactly as the live link does, and
collects the items instead of queueing them for a loop. It sends nothing (the base link drops and
counts a send without a connection), so it has made no TIMESYNC requests of its own: replies are
believed only for requests the log shows being sent (``sent_timesync``).
"""

from __future__ import annotations

from companion.mavlink.link import LinkItem, MavlinkLink
from companion.mavlink.options import LinkOptions


class OfflineLink(MavlinkLink):
    """A ``MavlinkLink`` clocked by logged times; ``items`` holds (time, item) in order.

    ``housekeeping``: run the link's timers (link-loss timeouts, stream requests) at each
    message's time, as the live link would have between messages.
    """

    def __init__(self, options: LinkOptions, housekeeping: bool = False) -> None:
        self.now_s = 0.0
        super().__init__(options, clock=lambda: self.now_s)
        self.items: list[tuple[float, LinkItem]] = []
        self.housekeeping = housekeeping

    def receive(self, msg: object, t_s: float) -> None:
        """One message from the autopilot, arrived at ``t_s`` (companion clock, s)."""
        self.now_s = t_s
        if self.housekeeping:
            self._housekeeping(t_s)
        self._handle(msg, t_s)

    def sent_timesync(self, ts1_ns: int) -> None:
        """A TIMESYNC request the logged companion sent: its reply will be believed."""
        super()._remember_sync(ts1_ns)

    def _emit(self, item: LinkItem) -> None:
        self.items.append((self.now_s, item))

    def _remember_sync(self, ts1_ns: int) -> None:
        """The link's own requests are never sent offline; see ``sent_timesync``."""
