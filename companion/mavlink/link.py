"""The MAVLink transport: one pymavlink connection, a receive thread, locked sends, subscriptions.

No vehicle logic lives here (cflib style): the pieces beside this module (heartbeat, offboard,
action, telemetry) are each one capability built on a :class:`Link`.

URLs are pymavlink's: ``udpin:127.0.0.1:14540`` listens (replies go to whoever sent last),
``udpout:127.0.0.1:14580`` sends to a fixed address.  MAVLink 2 is forced.

A socket error on receive closes and reopens the connection (after ``reopen_delay_s``), so a dead
link is retried for ever rather than ending the daemon.

Signing (MAVLink 2): with ``sign_key`` every message we send is signed, and only messages carrying a
valid signature with that key are accepted (pymavlink's signing, with the signature checked before
the stream's timestamp as the specification says: ``companion.mavlink.signing``).  Refused frames
count as ``bad_data`` and, among them, ``bad_signature`` (unsigned or wrongly signed); why a signed
frame was refused is in ``signing_refused`` (bad_signature, replayed, stale_stream).

Peer lock (``companion.mavlink.peer``): the first autopilot heartbeat locks the link on its address
and system id; frames from any other address or system are refused before they reach a
subscriber (counted in ``peer.refused``), and a listening (``udpin``) link sends only to the
locked address, where pymavlink would answer every address that ever sent to it.
"""

from __future__ import annotations

import errno
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its dialect

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from companion.errors import InputError  # noqa: E402
from companion.mavlink import signing  # noqa: E402
from companion.mavlink.peer import Address, PeerLock  # noqa: E402

Message = Any  # a pymavlink MAVLink_message; pymavlink ships no type stubs
Callback = Callable[[Message], None]

COMPANION_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
URL_PREFIXES = ("udpin:", "udpout:", "udp:", "tcp:", "tcpin:")
UDP_MAX_DATAGRAM_BYTES = 65535
QUIET_ERRNOS = (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED)  # as pymavlink's mavudp


@dataclass(frozen=True)
class LinkSettings:
    """Where and who: the pymavlink URL, our system/component ids, the target autopilot's ids."""

    url: str = "udpin:127.0.0.1:14540"
    source_system: int = 1
    source_component: int = COMPANION_COMPONENT_ID
    recv_timeout_s: float = 0.05
    reopen_delay_s: float = 0.5
    sign_key: bytes | None = field(default=None, repr=False)  # MAVLink 2 signing secret
    relock_after_s: float = 3.0  # the peer lock may move after this much autopilot silence

    def __post_init__(self) -> None:
        if self.sign_key is not None and len(self.sign_key) != 32:
            raise InputError(f"MAVLink signing key must be 32 bytes, got {len(self.sign_key)}")
        if not self.url.startswith(URL_PREFIXES):
            raise InputError(
                f"MAVLink URL must start with one of {URL_PREFIXES}, got {self.url!r} "
                "(e.g. udpin:127.0.0.1:14540)"
            )
        host_port = self.url.split(":", 1)[1]
        host, _, port = host_port.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise InputError(f"MAVLink URL needs host:port, got {self.url!r}")
        if not (0 < self.source_system < 256 and 0 <= self.source_component < 256):
            raise InputError("MAVLink system id must be 1-255 and component id 0-255")


def load_sign_key(path: str | Path) -> bytes:
    """A MAVLink 2 signing secret from a file of 64 hex characters (whitespace around allowed);
    see :func:`companion.mavlink.signing.load_key_file`."""
    return signing.load_key_file(path)


def _recvfrom(conn: Any) -> tuple[bytes, Address] | None:
    """One datagram and its source, or None if none is waiting (pymavlink's quiet errnos)."""
    try:
        data, addr = conn.port.recvfrom(UDP_MAX_DATAGRAM_BYTES)
    except OSError as exc:
        if exc.errno in QUIET_ERRNOS:
            return None
        raise
    return (data, (str(addr[0]), int(addr[1]))) if data else None


def _frame_per_datagram(conn: Any, peer: PeerLock) -> None:
    """Parse each UDP datagram on its own, and only from the locked peer.

    A UDP datagram carries whole frames, so bytes left over from the previous one are a truncated
    frame.  pymavlink keeps them and lets them swallow the start of the next datagram, so one
    garbage datagram from anyone on the port would cost the autopilot's next frame (a heartbeat,
    a position).  The SITL endpoint does the same.  Every datagram and message is put to ``peer``
    first; a listening socket's replies go to the locked address only (``conn.clients``)."""
    mav = conn.mav
    queue: deque[tuple[Address, Message]] = deque()
    conn.clients = set()  # nobody hears us before the autopilot's heartbeat has locked the link

    def recv_msg() -> Message | None:
        conn.pre_message()
        if not queue:
            got = _recvfrom(conn)
            if got is None or not peer.admits_address(got[1], time.monotonic()):
                return None
            if mav.buf_len() > 0:  # a truncated frame: drop it, wait for a header again
                mav.buf, mav.buf_index, mav.expected_length = bytearray(), 0, 8
                mav.have_prefix_error = False
            queue.extend((got[1], m) for m in mav.parse_buffer(bytearray(got[0])) or ())
        while queue:
            addr, msg = queue.popleft()
            if not peer.admits(addr, msg, time.monotonic()):
                continue
            if conn.udp_server and peer.address == addr and conn.clients != {addr}:
                conn.clients = {addr}
            conn.post_message(msg)
            return msg
        return None

    conn.recv_msg = recv_msg


class Link:
    """An open MAVLink connection with a receive thread dispatching messages by type.

    ``subscribe(type, cb)`` calls ``cb(msg)`` on the receive thread for each message of that type
    (``"*"`` for all); callbacks must be quick.  ``send(name, *fields)`` calls pymavlink's
    ``mav.<name>_send`` under a lock, so several threads may send.  ``target_system`` /
    ``target_component`` are learnt from the autopilot's heartbeat by the heartbeat piece.
    """

    def __init__(self, settings: LinkSettings) -> None:
        self.settings = settings
        self._send_lock = threading.Lock()
        self._subs_lock = threading.Lock()
        self._subs: dict[str, list[Callback]] = {}
        self._stop = threading.Event()
        self.signing_refused: dict[str, int] = {}  # why signed frames were refused
        self.peer = PeerLock(settings.relock_after_s)  # kept across reopens
        self._conn: Any = self._open()
        self.target_system = 1
        self.target_component = 1
        self.received = 0
        self.reopened = 0
        self.callback_errors = 0
        self.parse_errors = 0
        self.bad_data = 0
        self.bad_signature = 0  # frames refused for a missing or wrong signature (signing on)
        self.last_error: BaseException | None = None
        self.t0_monotonic_s = time.monotonic()
        self._thread = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._thread.start()

    def _open(self) -> Any:
        s = self.settings
        try:
            conn = mavutil.mavlink_connection(
                s.url, source_system=s.source_system, source_component=s.source_component
            )
        except OSError as exc:
            raise InputError(f"cannot open MAVLink {s.url}: {exc}") from None
        if s.sign_key is not None:
            # sign all we send; accept only correctly signed messages (no unsigned callback)
            signing.install(conn, s.sign_key, self.signing_refused)
        if isinstance(conn, mavutil.mavudp):
            _frame_per_datagram(conn, self.peer)
        return conn

    # -- subscriptions ------------------------------------------------------------------------
    def subscribe(self, msg_type: str, callback: Callback) -> None:
        with self._subs_lock:
            self._subs.setdefault(msg_type, []).append(callback)

    def unsubscribe(self, msg_type: str, callback: Callback) -> None:
        with self._subs_lock:
            cbs = self._subs.get(msg_type, [])
            if callback in cbs:
                cbs.remove(callback)

    def wait_for(
        self,
        msg_type: str,
        predicate: Callable[[Message], bool] = lambda m: True,
        timeout_s: float = 3.0,
    ) -> Message | None:
        """The next message of a type that satisfies ``predicate``, or None after ``timeout_s``."""
        got: list[Message] = []
        event = threading.Event()

        def cb(msg: Message) -> None:
            if not event.is_set() and predicate(msg):
                got.append(msg)
                event.set()

        self.subscribe(msg_type, cb)
        try:
            event.wait(timeout_s)
        finally:
            self.unsubscribe(msg_type, cb)
        return got[0] if got else None

    # -- sending ------------------------------------------------------------------------------
    def send(self, name: str, *fields: Any) -> None:
        """``send("heartbeat", type, autopilot, ...)`` calls ``mav.heartbeat_send(...)``."""
        with self._send_lock:
            getattr(self._conn.mav, f"{name}_send")(*fields)

    def time_boot_ms(self) -> int:
        """Milliseconds since this link opened (MAVLink ``time_boot_ms`` of what we send)."""
        return int((time.monotonic() - self.t0_monotonic_s) * 1000.0) & 0xFFFFFFFF

    # -- receiving ----------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._conn.recv_match(blocking=True, timeout=self.settings.recv_timeout_s)
            except (OSError, ValueError) as exc:  # socket closed/errored: reopen and carry on
                self.last_error = exc
                if self._stop.wait(self.settings.reopen_delay_s):
                    break
                self._reopen()
                continue
            except Exception as exc:  # noqa: BLE001 - a parser bug on odd bytes must not deafen us
                self.parse_errors += 1
                self.last_error = exc
                continue
            if msg is None:
                continue
            msg_type = msg.get_type()
            if msg_type == "BAD_DATA":  # garbage, or unsigned/badly signed when signing is on
                self.bad_data += 1
                if "signature" in str(getattr(msg, "reason", "")).lower():
                    self.bad_signature += 1
                continue
            if not isinstance(self._conn, mavutil.mavudp) and not self.peer.admits(
                None, msg, time.monotonic()
            ):
                continue  # a stream link: the system id only (UDP was checked per datagram)
            self.received += 1
            with self._subs_lock:
                cbs = [*self._subs.get(msg_type, ()), *self._subs.get("*", ())]
            for cb in cbs:
                try:
                    cb(msg)
                except Exception as exc:  # noqa: BLE001 - one bad callback must not stop rx
                    self.callback_errors += 1
                    self.last_error = exc

    def _reopen(self) -> None:
        with self._send_lock:
            try:
                self._conn.close()
            except OSError:
                pass
            try:
                self._conn = self._open()
                self.reopened += 1
            except InputError as exc:
                self.last_error = exc

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        with self._send_lock:
            try:
                self._conn.close()
            except OSError:
                pass

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
