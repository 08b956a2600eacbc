"""Zenoh in, for the daemon: poses and goals received, validated, logged, handed on.

The zenoh thread only queues ``(key, payload, receive_time_s)``; the daemon's own loop calls
:meth:`PoseIntake.poll`, which validates each payload with the time it *arrived* (so a slow
loop does not age messages), logs it to the flight log (``/poses`` or ``/poses_dropped`` with the
reason) and calls ``on_pose(person_id, t_s, xy_m)`` for the accepted ones.  The pipeline is thus
only ever called from one thread, and nothing a sender does can raise out of ``poll``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from companion.flightlog import FlightLog
from companion.grid import Room
from companion.messages import (
    POSE_KEY_EXPR,
    Drop,
    GoalMessage,
    MessageError,
    PoseMessage,
    PoseValidator,
    ValidatorSettings,
    decode_goal,
    goal_key,
)
from companion.zenoh_io import ReceiveQueue, Subscriber

OnPose = Callable[[str, float, np.ndarray], None]


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


class PoseIntake:
    """Subscribes to ``wary/humans/*/pose``; :meth:`poll` validates and forwards."""

    def __init__(
        self,
        session: zenoh.Session,
        room: Room,
        on_pose: OnPose,
        log: FlightLog | None = None,
        settings: ValidatorSettings | None = None,
        queue_len: int = 8192,
    ) -> None:
        self.validator = PoseValidator(room, settings or ValidatorSettings())
        self.queue = ReceiveQueue(queue_len)
        self._on_pose = on_pose
        self._log = log
        self.last_accepted: dict[str, PoseMessage] = {}
        self._sub = Subscriber(session, POSE_KEY_EXPR, self.queue)

    def poll(self) -> int:
        """Handle everything queued; returns how many poses were accepted."""
        accepted = 0
        for key, payload, rx_s in self.queue.drain():
            out = self.validator.validate(payload, rx_s, key)
            if isinstance(out, Drop):
                if self._log is not None:
                    self._log.log(
                        "/poses_dropped",
                        {
                            "reason": out.reason.value,
                            "detail": out.detail,
                            "id": out.person_id,
                            "key": key,
                            "bytes": len(payload),
                        },
                        _ns(rx_s),
                    )
                continue
            if self._log is not None:
                self._log.log(
                    "/poses",
                    {
                        "id": out.person_id,
                        "t": out.t_s,
                        "seq": out.seq,
                        "p": out.p_room_m,
                        "q": out.q_wxyz,
                        "rx": rx_s,
                    },  # fmt: skip
                    _ns(rx_s),
                    _ns(out.t_s),
                )
            self.last_accepted[out.person_id] = out
            self._on_pose(out.person_id, out.t_s, np.array(out.p_room_m[:2]))
            accepted += 1
        return accepted

    def counters(self) -> dict[str, int]:
        """Accepted and per-reason drop counts, plus queue overflow and receive totals."""
        c = self.validator.counters()
        c["queue_overflow"] = self.queue.overflowed
        c["received"] = self._sub.received
        return c

    def close(self) -> None:
        self._sub.close()


@dataclass
class GoalIntake:
    """Subscribes to ``wary/drones/<drone_id>/goal``; keeps the latest valid goal."""

    session: zenoh.Session
    drone_id: str
    room: Room

    def __post_init__(self) -> None:
        self.queue = ReceiveQueue(64)
        self.goal: GoalMessage | None = None
        self.dropped: dict[str, int] = {}
        self._sub = Subscriber(self.session, goal_key(self.drone_id), self.queue)

    def poll(self) -> GoalMessage | None:
        """The newest valid goal received since the last poll, or None."""
        new: GoalMessage | None = None
        for _key, payload, _rx in self.queue.drain():
            try:
                new = decode_goal(payload, self.room)
            except MessageError as exc:
                self.dropped[exc.reason.value] = self.dropped.get(exc.reason.value, 0) + 1
        if new is not None:
            self.goal = new
        return new

    def close(self) -> None:
        self._sub.close()
