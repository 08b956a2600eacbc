"""Which peer a link listens to: the autopilot it locked on, and nobody else (issue 14).

Over UDP anyone who can reach the companion's port can send it frames, and pymavlink's listening
socket (``udpin``) answers every address that ever sent to it.  A spoofed LOCAL_POSITION_NED from
another port was taken as telemetry (the daemon saw a tracking error and landed), and the spoofer
then received the daemon's whole stream.

:class:`PeerLock` (pure: time passed in) decides per datagram and per message:

- before any autopilot is heard, only an autopilot HEARTBEAT passes; it **locks** the link on its
  source address (UDP) and system id;
- then only frames from that address and that system id pass; the rest is refused, counted per
  reason (``foreign_address``, ``foreign_system``, ``before_autopilot``) and logged once per
  source;
- a lock whose autopilot has been silent for ``relock_after_s`` (the heartbeat timeout) may move to
  a new address, on an autopilot heartbeat of the **same** system id: a restarted autopilot sends
  from a new port.  (Without signing, whoever beats first then wins: signing, docs/signing.md, is
  what authenticates the autopilot; the lock only keeps other local senders out of a live link.)

The link (``companion.mavlink.link``) asks :meth:`PeerLock.admits_address` before parsing a
datagram, :meth:`PeerLock.admits` for each message, and sends only to the locked address.
"""

from __future__ import annotations

import logging
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

log = logging.getLogger(__name__)

Address = tuple[str, int]
MAX_LOGGED_SOURCES = 64  # a spoofer cycling ports is counted, not logged for ever
NOT_AUTOPILOTS = (
    mavlink2.MAV_TYPE_GCS,
    mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
    mavlink2.MAV_TYPE_GIMBAL,
    mavlink2.MAV_TYPE_CAMERA,
)


def is_autopilot_heartbeat(msg: Any) -> bool:
    """A heartbeat from a flight controller (not from a GCS, camera or another companion)."""
    return (
        msg.get_type() == "HEARTBEAT"
        and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
        and msg.type not in NOT_AUTOPILOTS
    )


class PeerLock:
    """The autopilot's address and system id, learnt from its first heartbeat (module docstring)."""

    def __init__(self, relock_after_s: float = 3.0) -> None:
        if not relock_after_s > 0:
            raise ValueError(f"relock_after_s must be > 0 s, got {relock_after_s}")
        self.relock_after_s = float(relock_after_s)
        self.address: Address | None = None
        self.system_id: int | None = None
        self.last_beat_s: float | None = None
        self.locks = 0  # 1 after the first lock, +1 for each move to a new address
        self.refused: dict[str, int] = {}
        self._logged: set[tuple[str, object]] = set()

    @property
    def locked(self) -> bool:
        return self.system_id is not None

    def _stale(self, now_s: float) -> bool:
        return self.last_beat_s is None or now_s - self.last_beat_s > self.relock_after_s

    def admits_address(self, addr: Address | None, now_s: float) -> bool:
        """Datagram level: from the locked address (or any, unlocked or stale)."""
        if addr is None or self.address is None or addr == self.address or self._stale(now_s):
            return True
        self._refuse("foreign_address", addr, None)
        return False

    def admits(self, addr: Address | None, msg: Any, now_s: float) -> bool:
        """Message level: True if ``msg`` (from ``addr``; None on a stream link) may be used.

        An autopilot heartbeat locks (or, stale, moves) the lock; BAD_DATA passes (the link
        counts it)."""
        if msg.get_type() == "BAD_DATA":
            return True
        sysid = int(msg.get_srcSystem())
        beat = is_autopilot_heartbeat(msg)
        if self.system_id is None:
            if not beat:
                self._refuse("before_autopilot", addr, sysid)
                return False
            self._lock(addr, sysid, now_s)
            return True
        if sysid != self.system_id:
            self._refuse("foreign_system", addr, sysid)
            return False
        if addr is not None and self.address is not None and addr != self.address:
            if not (beat and self._stale(now_s)):
                self._refuse("foreign_address", addr, sysid)
                return False
            self._lock(addr, sysid, now_s)
            return True
        if beat:
            self.last_beat_s = now_s
        return True

    def _lock(self, addr: Address | None, sysid: int, now_s: float) -> None:
        moved = self.address is not None and addr != self.address
        self.address, self.system_id, self.last_beat_s = addr, sysid, now_s
        self.locks += 1
        where = "a stream link" if addr is None else f"{addr[0]}:{addr[1]}"
        if moved:
            log.warning("MAVLink: autopilot system %d silent for over %.1f s, now heard from %s",
                        sysid, self.relock_after_s, where)  # fmt: skip
        else:
            log.info("MAVLink: locked on autopilot system %d at %s", sysid, where)

    def _refuse(self, reason: str, addr: Address | None, sysid: int | None) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1
        key = (reason, addr if reason == "foreign_address" else sysid)
        if key in self._logged or len(self._logged) >= MAX_LOGGED_SOURCES:
            return
        self._logged.add(key)
        src = "?" if addr is None else f"{addr[0]}:{addr[1]}"
        log.warning(
            "MAVLink: refused frames from %s (system %s): %s; the autopilot is system %s at %s",
            src, "?" if sysid is None else sysid, reason.replace("_", " "), self.system_id,
            "?" if self.address is None else f"{self.address[0]}:{self.address[1]}",
        )  # fmt: skip
