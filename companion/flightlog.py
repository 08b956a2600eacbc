"""The flight log: an MCAP file of JSON messages that opens in Foxglove (and any MCAP reader).

Channels (each message a JSON object; timestamps in nanoseconds):

===================  ===============================================================
``/poses``           every pose accepted (person id, t, p, q, seq)
``/poses_dropped``   every message dropped, with its reason and detail
``/belief``          the belief summary over (beta, goal)
``/plan``            the current plan (time-stamped waypoints, room frame)
``/setpoint``        the setpoints streamed (room frame position/velocity)
``/telemetry``       the vehicle's state from MAVLink (room frame)
===================  ===============================================================

Other topics may be added by name.  ``log_time`` is the receiver's wall clock when the message
was logged, ``publish_time`` the source time when there is one (else ``log_time``).

Crash safety: the writer closes the chunk in progress and flushes it to the OS at least every
``flush_interval_s`` (1 s default), from the writing thread and, when nothing is written, from a
background flusher, so a killed process loses at most that much.  A file cut short this way has
no summary and no footer: :func:`read_log` reads it to its last complete chunk, and
:func:`recover_log` rewrites it as a finished file that every MCAP reader opens (the ``mcap``
package's seeking and non-seeking readers both raise on the cut tail; docs/crash-restart.md).

Files (:func:`open_log_file`): the writer overwrites only what is its own, an empty file or an
earlier wary log (the MCAP header's ``library`` is ``wary``).  A symlink at the path is not
followed (``O_NOFOLLOW``), and another program's file, a FIFO or device, or a file with other hard
links is refused with one InputError and left as it was.
"""

from __future__ import annotations

import errno
import json
import math
import os
import stat
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from companion.errors import InputError

CHANNELS: dict[str, str] = {
    "/poses": "wary.Pose",
    "/poses_dropped": "wary.DroppedMessage",
    "/belief": "wary.Belief",
    "/plan": "wary.Plan",
    "/setpoint": "wary.Setpoint",
    "/telemetry": "wary.Telemetry",
}


def _schema(name: str) -> bytes:
    return json.dumps({"title": name, "type": "object"}).encode()


def _jsonable(obj: Any) -> Any:
    """numpy arrays/scalars -> lists/floats; non-finite floats -> None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy array or scalar
        return _jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def encode_json(obj: Any) -> bytes:
    """Compact JSON for a log record; NaN/inf become null rather than invalid JSON."""
    return json.dumps(_jsonable(obj), separators=(",", ":"), allow_nan=False).encode()


MCAP_MAGIC = b"\x89MCAP0\r\n"


_HEADER_OPCODE = 0x01
_OWN_LIBRARY = "wary"  # the MCAP header's library of the logs wary writes (and recovers)
#: Bytes of an existing file read to find its MCAP header (magic, opcode, length, 2 strings).
_HEAD_BYTES = 256


def header_library(head: bytes) -> str | None:
    """The ``library`` string of an MCAP file's Header record from its first bytes (magic,
    opcode 0x01, uint64 length, profile and library as uint32-length strings), or None."""
    if len(head) < 8 + 9 + 8 or head[:8] != MCAP_MAGIC or head[8] != _HEADER_OPCODE:
        return None
    at = 8 + 9
    (n_profile,) = struct.unpack_from("<I", head, at)
    at += 4 + n_profile
    if at + 4 > len(head):
        return None
    (n_library,) = struct.unpack_from("<I", head, at)
    lib = head[at + 4 : at + 4 + n_library]
    if len(lib) != n_library:
        return None
    return lib.decode("utf-8", errors="replace")


def is_own_log(head: bytes) -> bool:
    """Whether these first bytes are those of a log wary wrote (its MCAP header says so)."""
    lib = header_library(head)
    return lib is not None and lib.split(" ", 1)[0] == _OWN_LIBRARY


def _open_regular(p: Path, flags: int) -> tuple[int, os.stat_result]:
    """os.open without following a symlink at ``p`` (ELOOP) or waiting on a FIFO; the fd and
    its stat.  A symlink, a device, a FIFO or a file with other hard links is an InputError."""
    try:
        fd = os.open(p, flags | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise InputError(f"flight log {p}: is a symbolic link; not followed (give the file "
                             "itself)") from None  # fmt: skip
        raise InputError(f"cannot write flight log {p}: {exc.strerror or exc}") from None
    st = os.fstat(fd)
    why = None
    if not stat.S_ISREG(st.st_mode):
        why = "is not a regular file"
    elif st.st_nlink > 1:
        why = f"has {st.st_nlink} hard links (another name would be overwritten too)"
    if why is not None:
        os.close(fd)
        raise InputError(f"flight log {p}: {why}; refusing to write to it")
    os.set_blocking(fd, True)
    return fd, st


def open_log_file(path: str | os.PathLike[str]) -> IO[bytes]:
    """The flight log file, open for writing from its start: a new file, an empty one, or an
    earlier wary log (its MCAP header says so).  Anything else that exists is refused, never
    overwritten: another program's file, a symlink (not followed), a device or FIFO."""
    p = Path(path)
    fd, st = _open_regular(p, os.O_RDWR | os.O_CREAT)
    try:
        if st.st_size > 0 and not is_own_log(os.pread(fd, _HEAD_BYTES, 0)):
            raise InputError(f"flight log {p}: exists and is not a wary flight log "
                             f"({st.st_size} bytes); refusing to overwrite it (move it away or "
                             "give another log path)")  # fmt: skip
        os.ftruncate(fd, 0)
        return os.fdopen(fd, "wb")
    except BaseException:
        os.close(fd)
        raise


def preserve_unfinished(path: str | os.PathLike[str]) -> Path | None:
    """If ``path`` is a wary MCAP log without its footer (its writer was killed: a crash log),
    move it aside to ``STEM.unfinished-YYYYmmddTHHMMSS.mcap`` (its modification time) so that a
    restarted daemon writing the same path does not overwrite it; returns the new path.  A
    finished log, anything else (another program's file, a symlink: not followed) or no file:
    left alone (None)."""
    p = Path(path)
    try:
        fd, st = _open_regular(p, os.O_RDONLY)
    except InputError:
        return None
    try:
        head = os.pread(fd, _HEAD_BYTES, 0)
        size = st.st_size
        tail = os.pread(fd, 8, max(0, size - 8))
        mtime_s = st.st_mtime
    except OSError:
        return None
    finally:
        os.close(fd)
    if not is_own_log(head) or (size >= 16 and tail == MCAP_MAGIC):
        return None
    stamp = time.strftime("%Y%m%dT%H%M%S", time.localtime(mtime_s))
    for k in range(1000):
        dst = p.with_name(f"{p.stem}.unfinished-{stamp}{'' if k == 0 else f'-{k}'}{p.suffix}")
        if not dst.exists():
            try:
                p.rename(dst)
            except OSError as exc:
                raise InputError(f"cannot keep the unfinished flight log {p}: {exc}") from None
            return dst
    raise InputError(f"cannot keep the unfinished flight log {p}: too many with its name")


class FlightLog:
    """Writes an MCAP flight log; thread-safe; flushed at least every ``flush_interval_s``.

    ``log(topic, obj, log_time_ns, publish_time_ns=None)``: time is passed in (the daemon passes
    ``time.time_ns()``), so replayed runs log replayed times.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        flush_interval_s: float = 1.0,
        background_flush: bool = True,
        fsync: bool = False,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        if not (math.isfinite(flush_interval_s) and 0.0 < flush_interval_s <= 60.0):
            raise InputError(f"flush interval must be in (0, 60] s, got {flush_interval_s}")
        self.path = Path(path)
        #: where a previous, unfinished log at ``path`` (a killed writer's) was moved, if any
        self.preserved: Path | None = preserve_unfinished(self.path)
        self._file: IO[bytes] = open_log_file(self.path)  # closed in close()
        self._writer = Writer(self._file, compression=compression)
        self._writer.start(profile="", library="wary")
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._interval_s = flush_interval_s
        self._fsync = fsync
        self._dirty = False
        self._last_flush_s = time.monotonic()
        self._closed = False
        self.messages = 0
        self.flushes = 0
        for topic in CHANNELS:
            self._channel(topic)
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        if background_flush:
            self._flusher = threading.Thread(target=self._flush_loop, name="flightlog", daemon=True)
            self._flusher.start()

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            if not topic.startswith("/"):
                raise InputError(f"flight log topics start with '/', got {topic!r}")
            name = CHANNELS.get(topic, "wary" + topic.replace("/", "."))
            sid = self._writer.register_schema(name, "jsonschema", _schema(name))
            cid = self._writer.register_channel(topic, "json", sid)
            self._channels[topic] = cid
            self._seq[topic] = 0
        return cid

    def log(
        self, topic: str, obj: Any, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Append one JSON message on ``topic``."""
        data = encode_json(obj)
        with self._lock:
            if self._closed:
                raise ValueError("flight log is closed")
            cid = self._channel(topic)
            seq = self._seq[topic]
            self._seq[topic] = seq + 1
            self._writer.add_message(
                channel_id=cid,
                log_time=int(log_time_ns),
                data=data,
                publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
                sequence=seq & 0xFFFFFFFF,
            )
            self.messages += 1
            self._dirty = True
            if time.monotonic() - self._last_flush_s >= self._interval_s:
                self._flush_locked()

    def _flush_locked(self) -> None:
        if self._dirty:
            self._writer.flush()  # closes the chunk in progress, writes it, flushes the stream
            if self._fsync:
                os.fsync(self._file.fileno())
            self.flushes += 1
            self._dirty = False
        self._last_flush_s = time.monotonic()

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_loop(self) -> None:
        # wake at half the interval so data never waits more than one interval in memory
        while not self._stop.wait(self._interval_s / 2.0):
            with self._lock:
                if self._closed:
                    return
                if time.monotonic() - self._last_flush_s >= self._interval_s / 2.0:
                    self._flush_locked()

    def close(self) -> None:
        """Finish the file (summary and footer, so seeking readers open it) and close it."""
        self._stop.set()
        if self._flusher is not None:
            self._flusher.join(timeout=2.0)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class LogRecord:
    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: Any


def read_log(path: str | os.PathLike[str]) -> Iterator[LogRecord]:
    """Every message of a flight log in file order, finished or cut short (a killed writer).

    Reading stops quietly at an incomplete record at the end of a truncated file; a file that is
    not MCAP at all is an InputError.
    """
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise InputError(f"{path}: not an MCAP file")
        f.seek(0)
        records = StreamReader(f).records
        while True:
            try:
                r = next(records)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, OSError, struct.error):
                return  # truncated tail of a log whose writer was killed
            if isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message) and r.channel_id in channels:
                yield LogRecord(
                    channels[r.channel_id].topic, r.log_time, r.publish_time, json.loads(r.data)
                )


@dataclass(frozen=True)
class RecoveredLog:
    """What :func:`recover_log` kept: messages, their last log time, and whether the source was
    already finished (it had its footer)."""

    messages: int
    last_log_time_ns: int | None
    was_finished: bool


def _complete_records(f: IO[bytes]) -> Iterator[Any]:
    """The records of an MCAP stream up to the first incomplete one (a killed writer's tail)."""
    records = StreamReader(f).records
    while True:
        try:
            yield next(records)
        except StopIteration:
            return
        except (McapError, EOFError, ValueError, OSError, struct.error):
            return


def recover_log(
    src: str | os.PathLike[str], dst: str | os.PathLike[str], *, finished_ok: bool = True
) -> RecoveredLog:
    """Rewrite the flight log ``src`` (finished, or cut short by a killed writer) as a finished
    MCAP file ``dst``: every message of every complete chunk, the same schemas, channels, times
    and sequence numbers, then a summary and footer, so seeking readers (Foxglove,
    ``mcap.reader.make_reader``) open it.  ``src`` is only read; ``dst`` must differ from it."""
    src_p, dst_p = Path(src), Path(dst)
    if src_p.resolve() == dst_p.resolve():
        raise InputError(f"recover_log: {dst_p} is the source; write the recovered log elsewhere")
    try:
        f = open(src_p, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise InputError(f"cannot read flight log {src_p}: {exc.strerror or exc}") from None
    with f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise InputError(f"{src_p}: not an MCAP file")
        f.seek(-8, os.SEEK_END)
        was_finished = f.read(8) == b"\x89MCAP0\r\n"
        if was_finished and not finished_ok:
            raise InputError(f"{src_p}: already a finished MCAP file")
        f.seek(0)
        with open_log_file(dst_p) as out:
            w = Writer(out, compression=CompressionType.ZSTD)
            w.start(profile="", library="wary recover_log")
            schemas: dict[int, int] = {}
            channels: dict[int, int] = {}
            n, last = 0, None
            for r in _complete_records(f):
                if isinstance(r, Schema) and r.id not in schemas:
                    schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
                elif isinstance(r, Channel) and r.id not in channels:
                    sid = schemas.get(r.schema_id, 0)
                    channels[r.id] = w.register_channel(
                        r.topic, r.message_encoding, sid, dict(r.metadata)
                    )
                elif isinstance(r, Message) and r.channel_id in channels:
                    w.add_message(
                        channel_id=channels[r.channel_id],
                        log_time=r.log_time,
                        data=r.data,
                        publish_time=r.publish_time,
                        sequence=r.sequence,
                    )
                    n += 1
                    last = r.log_time if last is None else max(last, r.log_time)
            w.finish()
    return RecoveredLog(n, last, was_finished)
