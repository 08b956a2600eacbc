"""Zenoh in, for the daemon: poses and goals received, validated, logged, handed on.

The zenoh thread only queues ``(key, payload, receive_time_s)`` (and the sample's source);
the daemon's own loop calls :meth:`PoseIntake.poll`, which validates each payload with the time
it *arrived* (so a slow loop does not age messages), logs it to the flight log (``/poses`` or
``/poses_dropped`` with the reason) and calls ``on_pose(person_id, t_s, xy_m)`` for the accepted
ones.  The pipeline is thus only ever called from one thread, and nothing a sender does can raise
out of ``poll``.

An id's poses reach the pipeline once it has become a person (``confirm_poses`` accepted, see
:class:`~companion.messages.ValidatorSettings`); the first ones are held back until then and
handed on together, in order, so a throwaway id never becomes a track.  A new id refused because
the table is full is an unknown person, and an unknown person is a dangerous one:
:attr:`PoseIntake.hold_cause` then says why the drone must hold (the daemon holds on it).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import zenoh

from companion.flightlog import FlightLog
from companion.grid import Room
from companion.messages import (
    Drop,
    DropReason,
    GoalMessage,
    MessageError,
    PoseMessage,
    PoseValidator,
    ValidatorSettings,
    decode_goal,
    goal_key,
)
from companion.ros2_cdr import Ros2Settings, pose_key_exprs
from companion.zenoh_io import ReceiveQueue, Subscriber

OnPose = Callable[[str, float, np.ndarray], None]


class AcceptedPose(NamedTuple):
    """A pose handed on to the pipeline: whose, stamped when (wall, s), where (room frame x, y,
    m), and when it arrived (wall, s; the transit part of the daemon's latency report)."""

    person_id: str
    t_s: float
    xy_m: np.ndarray
    rx_s: float


logger = logging.getLogger(__name__)


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


class PoseIntake:
    """Subscribes to ``wary/humans/*/pose`` (and its ROS 2 keys, :func:`pose_key_exprs` of
    ``ros2``); :meth:`poll` validates (JSON or CDR, by encoding or content) and forwards."""

    def __init__(
        self,
        session: zenoh.Session,
        room: Room,
        on_pose: OnPose | None = None,
        log: FlightLog | None = None,
        settings: ValidatorSettings | None = None,
        queue_len: int = 8192,
        ros2: Ros2Settings | None = None,
    ) -> None:
        ros2 = ros2 or Ros2Settings()
        self.validator = PoseValidator(room, settings or ValidatorSettings(), ros2)
        self.queue = ReceiveQueue(queue_len)
        self._on_pose = on_pose
        self._log = log
        self.last_accepted: dict[str, PoseMessage] = {}
        self._held: dict[str, list[tuple[PoseMessage, float]]] = {}  # ids not yet a person
        self._subs = [Subscriber(session, k, self.queue) for k in pose_key_exprs(ros2)]

    def poll(self) -> list[AcceptedPose]:
        """Handle everything queued; returns the poses handed on to the pipeline, in order, each
        with its arrival time (and calls ``on_pose`` with each, if one was given)."""
        accepted: list[AcceptedPose] = []
        for item in self.queue.drain():
            key, payload, rx_s = item
            takeovers = self.validator.takeovers
            source, encoding = getattr(item, "source", None), getattr(item, "encoding", None)
            out = self.validator.validate(payload, rx_s, key, source, encoding)
            if isinstance(out, Drop):
                self._dropped(out, key, payload, rx_s)
                continue
            self._log_pose(out, rx_s)
            self.last_accepted[out.person_id] = out
            if self.validator.takeovers != takeovers:  # a new stream: the held poses are not hers
                self._held.pop(out.person_id, None)
            accepted += self._hand_on(out, rx_s)
        return accepted

    def _hand_on(self, msg: PoseMessage, rx_s: float) -> list[AcceptedPose]:
        """To the pipeline once the id is a person (with the poses held back till then)."""
        pid = msg.person_id
        state = self.validator.people.get(pid)
        if state is None or not state.person:
            if len(self._held) >= 2 * self.validator.settings.max_people:
                self._held = {k: v for k, v in self._held.items() if k in self.validator.people}
            held = self._held.setdefault(pid, [])
            held.append((msg, rx_s))
            # only the poses of the id's current stream (it may have been forgotten since)
            del held[: -(state.stream.poses if state is not None else 1)]
            return []
        out = []
        for m, rx in [*self._held.pop(pid, []), (msg, rx_s)]:
            pose = AcceptedPose(m.person_id, m.t_s, np.array(m.p_room_m[:2]), rx)
            if self._on_pose is not None:
                self._on_pose(pose.person_id, pose.t_s, pose.xy_m)
            out.append(pose)
        return out

    def _dropped(self, out: Drop, key: str, payload: bytes, rx_s: float) -> None:
        if out.reason is DropReason.TOO_MANY_PEOPLE and self.validator.refused_people == 1:
            logger.warning("pose intake: %s; the drone must hold", self.hold_cause)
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

    def _log_pose(self, out: PoseMessage, rx_s: float) -> None:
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

    @property
    def hold_cause(self) -> str | None:
        """Why the drone must hold (an unknown person was refused), or None: kept for the flight
        from the first refusal on (:meth:`PoseValidator.hold_cause`)."""
        return self.validator.hold_cause()

    def counters(self) -> dict[str, int]:
        """Accepted and per-reason drop counts, plus queue overflow and receive totals."""
        c = self.validator.counters()
        c["queue_overflow"] = self.queue.overflowed
        c["received"] = sum(sub.received for sub in self._subs)
        return c

    def close(self) -> None:
        for sub in self._subs:
            sub.close()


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
