"""MAVLink 2 message signing for the SITL: key files, and which messages must be signed.

Off by default.  With a key (a file holding the 32-byte secret as 64 hex characters, whitespace
around it allowed), the endpoint signs everything it sends and refuses every message that can move
the vehicle or change its settings unless it carries a valid signature with that key: commands,
setpoints, mode changes, parameter writes.  Refused messages are dropped without an answer (as PX4
does: an unauthenticated sender learns nothing) and counted per message type.  Read-only traffic
(heartbeats, parameter reads, pings) is accepted unsigned so a ground station can still watch.

Signing state is pymavlink's (``MAVLink.signing`` with ``allow_unsigned_callback``): the callback
is asked about every message whose signature is missing *or wrong*.  The signature check itself is
:meth:`SigningPolicy.check_signature`, in the order of the MAVLink 2 specification and its C
reference: the 48-bit signature first, then the timestamp of the logical stream (link id, system,
component).  pymavlink 2.4.50 records the stream's timestamp before it compares the signature, so
one forged frame with a genuine stream's ids and a far-future timestamp would make the genuine
sender's frames look like replays (a denial of service); here only a correctly signed frame moves
a stream's timestamp.  Why signed frames were refused is counted (bad_signature, replayed,
stale_stream), next to the refusals per message type.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import hmac
import logging
import os
import stat
import string
from pathlib import Path
from typing import Any

from sitl.errors import SitlError

log = logging.getLogger(__name__)

#: Messages that must be signed when signing is on (MAVLink message ids).
GUARDED_MESSAGE_IDS: dict[int, str] = {
    11: "SET_MODE",
    23: "PARAM_SET",
    69: "MANUAL_CONTROL",
    75: "COMMAND_INT",
    76: "COMMAND_LONG",
    82: "SET_ATTITUDE_TARGET",
    84: "SET_POSITION_TARGET_LOCAL_NED",
    86: "SET_POSITION_TARGET_GLOBAL_INT",
    256: "SETUP_SIGNING",
}


#: A key file is 64 hex characters and a newline; larger is not a key file (``/dev/zero``).
MAX_KEY_FILE_BYTES = 4096


def load_key(path: str | Path) -> bytes:
    """The 32-byte secret from a key file of 64 hex characters; a clear error for anything else
    (a device or FIFO is refused unread); a key readable by other users is logged as a warning."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
        try:
            st = os.fstat(fd)
            raw = os.read(fd, MAX_KEY_FILE_BYTES + 1) if stat.S_ISREG(st.st_mode) else None
        finally:
            os.close(fd)
    except OSError as exc:
        raise SitlError(f"signing key {p}: cannot read ({exc.strerror or exc})") from None
    except ValueError:  # open() refuses a path with a NUL in it
        raise SitlError(f"signing key {str(p)!r}: not a usable path") from None
    if raw is None or len(raw) > MAX_KEY_FILE_BYTES:
        raise SitlError(f"signing key {p}: not a regular file of at most {MAX_KEY_FILE_BYTES} "
                        "bytes (a key file holds 64 hex characters)")  # fmt: skip
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise SitlError(f"signing key {p}: not a text file of 64 hex characters") from None
    if len(text) != 64:
        raise SitlError(f"signing key {p}: expected 64 hex characters (32 bytes), got {len(text)}")
    if any(c not in string.hexdigits for c in text):
        raise SitlError(f"signing key {p}: contains characters that are not hex digits")
    key = bytes.fromhex(text)
    if key == bytes(32):
        raise SitlError(f"signing key {p}: the all-zero key disables signing in MAVLink; refused")
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("warning: signing key %s is accessible by other users (mode %04o): "
                    "chmod 600 %s", p, stat.S_IMODE(st.st_mode), p)  # fmt: skip
    return key


#: A new stream is accepted if its timestamp is at most one minute (10 us units) behind ours.
NEW_STREAM_WINDOW_10US = 60 * 100_000


class SigningPolicy:
    """Decides which unsigned (or wrongly signed) messages to accept, and counts the refusals."""

    def __init__(self) -> None:
        self.refused: collections.Counter[str] = collections.Counter()
        self.signature_refused: collections.Counter[str] = collections.Counter()

    def check_signature(self, mav: Any, msgbuf: bytearray, src_system: int, src_comp: int) -> bool:
        """Stands in for pymavlink's ``MAVLink.check_signature`` (module docstring): signature
        SHA-256(secret || frame up to the signature)[:6], then a strictly increasing timestamp per
        stream, a new stream at most a minute behind ours; only accepted frames update state."""
        sg = mav.signing
        if len(msgbuf) < 19:
            self.signature_refused["bad_signature"] += 1
            return False
        want = hashlib.sha256(bytes(sg.secret_key) + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(want, bytes(msgbuf[-6:])):
            self.signature_refused["bad_signature"] += 1
            return False
        ts = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        stream = (int(msgbuf[-13]), int(src_system), int(src_comp))
        last = sg.stream_timestamps.get(stream)
        if last is not None and ts <= last:
            self.signature_refused["replayed"] += 1
            return False
        if last is None and ts + NEW_STREAM_WINDOW_10US < sg.timestamp:
            self.signature_refused["stale_stream"] += 1
            return False
        sg.stream_timestamps[stream] = ts
        sg.timestamp = max(sg.timestamp, ts)
        return True

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())

    def allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        name = GUARDED_MESSAGE_IDS.get(int(msg_id))
        if name is None:
            return True
        self.refused[name] += 1
        return False


def setup_signing_action(signing_on: bool, armed: bool, key: bytes, initial_timestamp: int) -> str:
    """What SETUP_SIGNING does, as PX4 documents it (docs/signing.md): refused while armed; with
    no key yet it is accepted unsigned and turns signing on; with a key it has reached us only if
    signed with that key (a guarded message), and changes the key, or turns signing off when the
    key is all zero (PX4 asks for a zero timestamp too; here any all-zero key means off, as
    :func:`load_key` refuses it as a key).  Returns ``enable``, ``change``, ``disable``,
    ``refused_armed`` or ``ignored`` (an all-zero key while signing is off)."""
    if initial_timestamp < 0:
        raise SitlError(f"SETUP_SIGNING initial_timestamp must be >= 0, got {initial_timestamp}")
    if armed:
        return "refused_armed"
    zero = key == bytes(len(key))
    if not signing_on:
        return "ignored" if zero else "enable"
    return "disable" if zero else "change"


def enable(conn: Any, key: bytes, policy: SigningPolicy) -> None:
    """Turn signing on for a pymavlink connection (``mavfile.setup_signing``): sign everything we
    send, and ask ``policy`` about every incoming message without a valid signature."""
    if len(key) != 32:
        raise SitlError("signing key must be 32 bytes")
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=policy.allow_unsigned)
    conn.mav.check_signature = functools.partial(policy.check_signature, conn.mav)
