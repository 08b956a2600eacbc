"""MAVLink 2 message signing for the companion: key files, and a signature check in spec order.

A key file holds the 32-byte secret as 64 hex characters (whitespace around it allowed); the same
file is read by ``wary companion`` (``[mavlink] signing_key_file`` or ``--sign-key``) and by
``wary sitl --sign-key``.  :func:`make_key_file` writes a fresh one with mode 0600 (``wary
companion --make-key FILE``); :func:`permission_warning` says when a key file is readable by other
users, and :func:`load_key_file` logs that warning every time it reads such a key.  A key file
must be a regular file of at most ``MAX_KEY_FILE_BYTES`` (``/dev/zero`` or a FIFO is refused in
one line, never read into memory or waited on).

Signature check.  The MAVLink 2 signing specification (mavlink.io/en/guide/message_signing.html)
and its C reference (``mavlink_signature_check`` in ``mavlink_helpers.h``) first compare the 48-bit
signature, SHA-256(secret || header || payload || CRC || link id || timestamp) truncated to 6
bytes, and only then check and record the timestamp of the logical stream (link id, system id,
component id).  pymavlink 2.4.50's ``MAVLink.check_signature`` records the stream's timestamp
*before* comparing the signature, so one forged frame carrying a genuine stream's ids and a
far-future timestamp makes every later genuine frame of that stream look like a replay: a denial
of service by anyone who can send a datagram.  :func:`install` replaces that method on one
connection with :func:`check_signature`, which follows the specification's order.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import logging
import os
import stat
import string
from pathlib import Path
from typing import Any

from companion.errors import InputError

log = logging.getLogger(__name__)

KEY_BYTES = 32
#: A key file is 64 hex characters and a newline; larger is not a key file (``/dev/zero``).
MAX_KEY_FILE_BYTES = 4096
SIGNATURE_BYTES = 6  # the truncated SHA-256
#: A new stream is accepted if its timestamp is at most one minute (10 us units) behind ours.
NEW_STREAM_WINDOW_10US = 60 * 100_000


def parse_key_text(text: str, where: str) -> bytes:
    """64 hex characters (whitespace around allowed) -> the 32-byte secret; InputError otherwise.

    The all-zero key is refused: SETUP_SIGNING with it means "disable signing" in MAVLink."""
    t = text.strip()
    if len(t) != 2 * KEY_BYTES or any(c not in string.hexdigits for c in t):
        raise InputError(f"signing key {where}: expected 64 hex characters (a 32-byte secret)")
    key = bytes.fromhex(t)
    if key == bytes(KEY_BYTES):
        raise InputError(
            f"signing key {where}: the all-zero key means 'no signing' in MAVLink; refused"
        )
    return key


def _read_key_bytes(p: Path) -> tuple[bytes, int]:
    """(contents, mode) of a key file: a regular file of at most ``MAX_KEY_FILE_BYTES``, read
    without blocking on a FIFO or loading a device (``/dev/zero``) into memory."""
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        raise InputError(f"signing key {p}: cannot read it ({exc.strerror or exc})") from None
    except ValueError:  # open() refuses a path with a NUL in it
        raise InputError(f"signing key {str(p)!r}: not a usable path") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"signing key {p}: not a regular file (a key file holds 64 hex "
                             "characters)")  # fmt: skip
        data = os.read(fd, MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        raise InputError(f"signing key {p}: cannot read it ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    if len(data) > MAX_KEY_FILE_BYTES:
        raise InputError(f"signing key {p}: larger than {MAX_KEY_FILE_BYTES} bytes (a key file "
                         "holds 64 hex characters)")  # fmt: skip
    return data, st.st_mode


def load_key_file(path: str | Path) -> bytes:
    """The 32-byte secret from a key file, or one clear InputError; a file readable by other
    users is logged as a warning (:func:`permission_warning`)."""
    p = Path(path)
    data, mode = _read_key_bytes(p)
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise InputError(f"signing key {p}: not a text file of 64 hex characters") from None
    key = parse_key_text(text, str(p))
    warning = _mode_warning(p, mode)
    if warning:
        log.warning("%s", warning)
    return key


def make_key_file(path: str | Path) -> bytes:
    """Write a fresh random key (``os.urandom``) as 64 hex characters to a NEW file, mode 0600.

    Refuses to overwrite an existing file (a key in use would be lost)."""
    p = Path(path)
    key = os.urandom(KEY_BYTES)
    while key == bytes(KEY_BYTES):  # pragma: no cover - probability 2**-256
        key = os.urandom(KEY_BYTES)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise InputError(f"signing key {p}: already exists; not overwritten") from None
    except OSError as exc:
        raise InputError(f"signing key {p}: cannot create it ({exc.strerror or exc})") from None
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    os.chmod(p, 0o600)  # the umask may have narrowed it further; never widened
    return key


def permission_warning(path: str | Path) -> str | None:
    """A one-line warning if the key file can be read by its group or by other users."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except OSError:
        return None
    return _mode_warning(p, mode)


def _mode_warning(p: Path, mode: int) -> str | None:
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        return (
            f"warning: signing key {p} is accessible by other users (mode "
            f"{stat.S_IMODE(mode):04o}); anyone who reads it can command the vehicle: "
            f"chmod 600 {p}"
        )
    return None


def signature_ok(key: bytes, frame: bytes | bytearray) -> bool:
    """True if the last 6 bytes of a signed MAVLink 2 frame are its signature under ``key``."""
    if len(frame) < 13 + SIGNATURE_BYTES:
        return False
    want = hashlib.sha256(bytes(key) + bytes(frame[:-SIGNATURE_BYTES])).digest()[:SIGNATURE_BYTES]
    return hmac.compare_digest(want, bytes(frame[-SIGNATURE_BYTES:]))


def frame_link_and_timestamp(frame: bytes | bytearray) -> tuple[int, int]:
    """(link id, 48-bit timestamp in 10 us units since 2015-01-01) of a signed frame's trailer."""
    link_id = frame[-13]
    ts = int.from_bytes(bytes(frame[-12:-SIGNATURE_BYTES]), "little")
    return int(link_id), ts


def check_signature(
    mav: Any, msgbuf: bytearray, src_system: int, src_component: int, counts: dict[str, int]
) -> bool:
    """Replacement for pymavlink's ``MAVLink.check_signature``, in the specification's order:
    signature first, then the stream's timestamp (strictly increasing per (link, system,
    component); a new stream at most one minute behind our own timestamp); only an accepted
    frame updates the stream and our timestamp.  ``counts`` collects why frames were refused."""
    signing = mav.signing
    if not signature_ok(signing.secret_key, msgbuf):
        counts["bad_signature"] = counts.get("bad_signature", 0) + 1
        return False
    link_id, ts = frame_link_and_timestamp(msgbuf)
    stream = (link_id, int(src_system), int(src_component))
    last = signing.stream_timestamps.get(stream)
    if last is not None and ts <= last:
        counts["replayed"] = counts.get("replayed", 0) + 1
        return False
    if last is None and ts + NEW_STREAM_WINDOW_10US < signing.timestamp:
        counts["stale_stream"] = counts.get("stale_stream", 0) + 1
        return False
    signing.stream_timestamps[stream] = ts
    signing.timestamp = max(signing.timestamp, ts)
    return True


def install(conn: Any, key: bytes, counts: dict[str, int]) -> None:
    """Signing on for a pymavlink connection: sign all we send; accept only frames with a valid
    signature with ``key`` (no unsigned callback), checked by :func:`check_signature`."""
    if len(key) != KEY_BYTES:
        raise InputError(f"MAVLink signing key must be {KEY_BYTES} bytes, got {len(key)}")
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None)
    conn.mav.check_signature = functools.partial(check_signature, conn.mav, counts=counts)
