"""Autopilot parameters, read by name (the MAVLink parameter protocol, PARAM_REQUEST_READ).

One capability over a :class:`~companion.mavlink.link.Link`: :meth:`Params.read` asks for one
parameter and waits for its PARAM_VALUE from the autopilot the link targets.  An autopilot that
does not have the parameter does not answer (PX4 and ``wary sitl`` alike), so a read returns None
after its timeout; a lost request is retried once within that time.
"""

from __future__ import annotations

import math
import threading

from companion.mavlink.link import Link, Message

PARAM_ID_MAX_CHARS = 16  # MAVLink's param_id field


def param_id(msg: Message) -> str:
    """A PARAM_VALUE's name as a str (pymavlink gives str or bytes, NUL-padded to 16)."""
    raw = msg.param_id
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).split(b"\0", 1)[0].decode("ascii", errors="replace")
    return str(raw).split("\0", 1)[0].strip()


class Params:
    """Reads the target autopilot's parameters (``read``); thread-safe as the link is."""

    def __init__(self, link: Link) -> None:
        self._link = link

    def read(self, name: str, timeout_s: float = 1.0) -> float | None:
        """The value of parameter ``name`` as its PARAM_VALUE carries it (a float), or None if
        the autopilot did not answer within ``timeout_s`` (it does not have it)."""
        if not 0 < len(name) <= PARAM_ID_MAX_CHARS or not name.isascii():
            raise ValueError(f"parameter name must be 1-16 ASCII characters, got {name!r}")
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"parameter read timeout must be > 0 s, got {timeout_s}")
        link = self._link
        got: list[float] = []
        answered = threading.Event()

        def on_value(msg: Message) -> None:
            if (
                param_id(msg) == name
                and msg.get_srcSystem() == link.target_system
                and msg.get_srcComponent() == link.target_component
            ):
                got.append(float(msg.param_value))
                answered.set()

        link.subscribe("PARAM_VALUE", on_value)  # before asking: the answer may come at once
        try:
            for _ in range(2):  # one retry: a request (or its answer) lost on UDP
                link.send("param_request_read", link.target_system, link.target_component,
                          name.encode("ascii"), -1)  # fmt: skip
                if answered.wait(timeout_s / 2.0):
                    return got[0]
        finally:
            link.unsubscribe("PARAM_VALUE", on_value)
        return None
