"""Provisioning a MAVLink 2 signing key on an autopilot (``wary companion --provision-key FILE``).

The standard way, as PX4 and ArduPilot take it (docs/signing.md): send ``SETUP_SIGNING`` (the
32-byte key and an initial timestamp) to the autopilot, over a link you trust, with the vehicle
disarmed.  An autopilot that already signs takes a new key only in a ``SETUP_SIGNING`` signed with
its current key (``current_key``).  The message has no acknowledgement, so success is shown the
only way it can be: a link with the NEW key then hears the autopilot's correctly signed heartbeat.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from companion.errors import InputError
from companion.mavlink.heartbeat import AutopilotInfo, Heartbeat
from companion.mavlink.link import Link, LinkSettings
from companion.mavlink.signing import KEY_BYTES

EPOCH_2015_S = 1420070400  # MAVLink signing timestamps count 10 us units from 2015-01-01 UTC


def signing_timestamp_10us(wall_s: float) -> int:
    """A wall-clock time (Unix seconds) as a MAVLink signing timestamp (10 us since 2015)."""
    if not wall_s >= EPOCH_2015_S:
        raise InputError(f"the wall clock ({wall_s:.0f} s) is before 2015: cannot sign")
    return int((wall_s - EPOCH_2015_S) * 100_000)


@dataclass(frozen=True)
class ProvisionResult:
    ok: bool
    autopilot: AutopilotInfo
    detail: str


def provision(
    url: str,
    new_key: bytes,
    current_key: bytes | None = None,
    timeout_s: float = 10.0,
    wall_s: float | None = None,
) -> ProvisionResult:
    """Send SETUP_SIGNING with ``new_key`` to the autopilot on ``url`` and check that it signs
    with it.  ``current_key``: the key the autopilot signs with now, if any (the message is then
    signed with it).  Raises TimeoutError if no autopilot is heard, InputError if it is armed."""
    if len(new_key) != KEY_BYTES or new_key == bytes(KEY_BYTES):
        raise InputError("the new signing key must be 32 bytes and not all zero")
    if not timeout_s > 0:
        raise InputError(f"provisioning timeout must be > 0 s, got {timeout_s}")
    link = Link(LinkSettings(url=url, sign_key=current_key))
    hb = Heartbeat(link)
    try:
        info = hb.wait_autopilot(timeout_s)
        if info.armed:
            raise InputError(
                f"autopilot system {info.system_id} is armed: disarm it before changing its "
                "signing key (PX4 refuses SETUP_SIGNING while armed)"
            )
        ts = signing_timestamp_10us(time.time() if wall_s is None else wall_s)
        link.send("setup_signing", info.system_id, info.component_id, list(new_key), ts)
        time.sleep(0.2)  # let the datagram leave before the socket closes
    finally:
        hb.close()
        link.close()
    link = Link(LinkSettings(url=url, sign_key=new_key))
    hb = Heartbeat(link)
    try:
        signed = hb.wait_autopilot(timeout_s)
        return ProvisionResult(True, signed, "the autopilot signs with the new key")
    except TimeoutError:
        return ProvisionResult(
            False,
            info,
            f"no heartbeat signed with the new key within {timeout_s:g} s "
            f"({link.bad_signature} frames with a missing or other signature): the autopilot "
            "did not take the key (signing with another key already? pass it as --sign-key)",
        )
    finally:
        hb.close()
        link.close()
