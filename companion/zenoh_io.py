"""Zenoh transport: sessions, a publisher and a subscriber.  No message logic lives here.

Peer mode on loopback by default: no router is needed, and with multicast scouting off nothing
leaves 127.0.0.1.  By convention the companion *listens* on ``tcp/127.0.0.1:7447`` and the bridge
(and viewers) *connect* to it; zenoh keeps retrying a connect endpoint, so start order does not
matter.  A site's deployment sets ``mode``/``connect``/``listen`` to join its routers and passes
TLS (``transport/link/tls``) and access control (``access_control``) sections through untouched;
see docs/companion.md.  :func:`open_session` first checks the TLS certificate files
(:func:`check_tls`); the lab setup with mutual TLS and an ACL is docs/zenoh-security.md.

The subscriber stamps each sample with the receiver's clock on arrival and hands
``(key, payload_bytes, receive_time_s)`` to a callback or a bounded :class:`ReceiveQueue`; the
queue's items (:class:`Received`) also carry the publisher's zenoh id when the sample names one
(``source_info``, which a publisher may set; None otherwise), so that rate limits can be kept per
source.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from companion.errors import InputError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_TLS_ENDPOINT = "tls/127.0.0.1:7447"
MODES = ("peer", "client", "router")

# Friendly names for the config sections a site passes through; any other zenoh config path
# (slash-separated, as in zenoh's DEFAULT_CONFIG.json5) may be given in ``json5`` too.
PASSTHROUGH_SECTIONS = {"tls": "transport/link/tls", "access_control": "access_control"}

Handler = Callable[[str, bytes, float], None]
CDR_ENCODING = zenoh.Encoding.APPLICATION_CDR  # ROS 2 messages (companion.ros2_cdr)

# zenoh 1.10's transport/link/tls file keys -> the PEM block each must hold (docs/zenoh-security.md)
TLS_FILE_KEYS = {
    "root_ca_certificate": "CERTIFICATE",
    "listen_certificate": "CERTIFICATE",
    "listen_private_key": "PRIVATE KEY",
    "connect_certificate": "CERTIFICATE",
    "connect_private_key": "PRIVATE KEY",
}


@dataclass(frozen=True)
class ZenohSettings:
    """How to open a session.

    ``listen``/``connect``: zenoh endpoints such as ``tcp/127.0.0.1:7447`` or
    ``tls/host:7447``.  ``multicast_scouting``: off by default so a default session stays on
    loopback.  ``json5``: zenoh config path -> JSON-able value, inserted last (so it wins), e.g.
    ``{"transport/link/tls": {...}, "access_control": {...}}``.  ``config_file``: a zenoh JSON5
    config file to start from; its own mode, endpoints and scouting then stay unless given here
    (``mode``/``multicast_scouting`` not None, ``listen``/``connect`` not empty).  Without a file,
    ``mode`` None is ``peer`` and ``multicast_scouting`` None is off.
    """

    mode: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool | None = None
    json5: Mapping[str, Any] = field(default_factory=dict)
    config_file: str | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise InputError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if not isinstance(ep, str) or "/" not in ep:
                raise InputError(f"zenoh endpoint must look like 'tcp/127.0.0.1:7447', got {ep!r}")

    @staticmethod
    def listening(endpoint: str = DEFAULT_ENDPOINT) -> ZenohSettings:
        """Preset: a loopback peer that others connect to (the companion)."""
        return ZenohSettings(listen=(endpoint,))

    @staticmethod
    def connecting(endpoint: str = DEFAULT_ENDPOINT) -> ZenohSettings:
        """Preset: a loopback peer that connects to a listening one (bridge, viewers)."""
        return ZenohSettings(connect=(endpoint,))

    @staticmethod
    def from_mapping(table: Mapping[str, Any], where: str = "[zenoh]") -> ZenohSettings:
        """From a config table: mode, listen, connect, multicast_scouting, config_file, tls,
        access_control, json5 (a table of zenoh config path -> value)."""
        known = {"mode", "listen", "connect", "multicast_scouting", "config_file", "json5"}
        known |= set(PASSTHROUGH_SECTIONS)
        unknown = set(table) - known
        if unknown:
            raise InputError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(known)})")
        json5: dict[str, Any] = {}
        for name, path in PASSTHROUGH_SECTIONS.items():
            if name in table:
                if not isinstance(table[name], Mapping):
                    raise InputError(f"{where}: '{name}' must be a table")
                json5[path] = dict(table[name])
        extra = table.get("json5", {})
        if not isinstance(extra, Mapping):
            raise InputError(f"{where}: 'json5' must be a table of zenoh config path -> value")
        json5.update(extra)

        def endpoints(key: str) -> tuple[str, ...]:
            v = table.get(key, [])
            if isinstance(v, str):
                v = [v]
            if not isinstance(v, list) or not all(isinstance(e, str) for e in v):
                raise InputError(f"{where}: '{key}' must be a list of endpoint strings")
            return tuple(v)

        scouting = table.get("multicast_scouting")
        if scouting is not None and not isinstance(scouting, bool):
            raise InputError(f"{where}: 'multicast_scouting' must be true or false")
        cfile = table.get("config_file")
        if cfile is not None and not isinstance(cfile, str):
            raise InputError(f"{where}: 'config_file' must be a path string")
        return ZenohSettings(
            mode=None if "mode" not in table else str(table["mode"]),
            listen=endpoints("listen"),
            connect=endpoints("connect"),
            multicast_scouting=scouting,
            json5=json5,
            config_file=cfile,
        )


def build_config(settings: ZenohSettings) -> zenoh.Config:
    """The zenoh Config for these settings; a bad path or value is an InputError."""
    try:
        config = (
            zenoh.Config.from_file(settings.config_file) if settings.config_file else zenoh.Config()
        )
    except zenoh.ZError as exc:
        raise InputError(f"zenoh config file {settings.config_file}: {exc}") from None
    # with a config file, only what the settings give explicitly overrides the file's own values
    from_file = settings.config_file is not None
    mode = settings.mode if settings.mode is not None or from_file else "peer"
    scouting = settings.multicast_scouting
    if scouting is None and not from_file:
        scouting = False
    items: list[tuple[str, Any]] = [
        ("mode", mode),
        ("listen/endpoints", list(settings.listen)),
        ("connect/endpoints", list(settings.connect)),
        ("scouting/multicast/enabled", scouting),
    ]
    items = [(k, v) for k, v in items if v is not None and not (from_file and v == [])]
    items += settings.json5.items()
    for path, value in items:
        try:
            config.insert_json5(path, json.dumps(value))
        except (zenoh.ZError, TypeError, ValueError) as exc:
            raise InputError(f"zenoh config '{path}' = {value!r}: {exc}") from None
    return config


def _endpoints(config: zenoh.Config, path: str) -> Iterator[str]:
    """The endpoint strings at ``listen/endpoints`` or ``connect/endpoints`` (a list, or a table
    of lists per mode)."""
    value = json.loads(config.get_json(path))
    lists = value.values() if isinstance(value, dict) else [value]
    for eps in lists:
        yield from (e for e in (eps or []) if isinstance(e, str))


def _check_pem(key: str, file: Any, block: str) -> None:
    if not isinstance(file, str) or not file:
        raise InputError(f"zenoh tls {key}: expected a file path, got {file!r}")
    try:
        text = Path(file).read_text(encoding="ascii", errors="replace")
    except OSError as exc:
        raise InputError(f"zenoh tls {key}: cannot read {file}: {exc.strerror or exc}") from None
    # "-----BEGIN PRIVATE KEY-----", "-----BEGIN EC PRIVATE KEY-----", "-----BEGIN CERTIFICATE-----"
    if not any(
        line.startswith("-----BEGIN ") and line.rstrip().endswith(f"{block}-----")
        for line in text.splitlines()
    ):
        raise InputError(f"zenoh tls {key}: {file} holds no PEM {block} block")


def check_tls(config: zenoh.Config) -> None:
    """Refuse, as one InputError naming the key and file, a TLS setup zenoh would fail on late.

    Every file key set in ``transport/link/tls`` must be a readable PEM file of the right kind.
    With a ``tls/`` endpoint: ``root_ca_certificate`` is required (a lab CA, never the public web
    roots); listening needs ``listen_certificate`` and ``listen_private_key``; connecting with
    ``enable_mtls`` needs ``connect_certificate`` and ``connect_private_key`` (without them a
    peer would retry for ever, silently, against a listener that refuses it).
    """
    tls = json.loads(config.get_json("transport/link/tls"))
    for key, block in TLS_FILE_KEYS.items():
        if tls.get(key) is not None:
            _check_pem(key, tls[key], block)
    listen = any(e.startswith("tls/") for e in _endpoints(config, "listen/endpoints"))
    connect = any(e.startswith("tls/") for e in _endpoints(config, "connect/endpoints"))
    need: list[str] = []
    if listen or connect:
        need.append("root_ca_certificate")
    if listen:
        need += ["listen_certificate", "listen_private_key"]
    if connect and tls.get("enable_mtls"):
        need += ["connect_certificate", "connect_private_key"]
    missing = [k for k in need if tls.get(k) is None]
    if missing:
        raise InputError(
            f"zenoh tls: {', '.join(missing)} required for the tls/ endpoints "
            "(transport/link/tls; see docs/zenoh-security.md)"
        )


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a zenoh session; failing to bind or parse is an InputError naming the endpoint.

    TLS file settings are checked first (:func:`check_tls`)."""
    config = build_config(settings)
    check_tls(config)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise InputError(
            f"cannot open zenoh session (mode {settings.mode}, listen {list(settings.listen)}, "
            f"connect {list(settings.connect)}): {exc}"
        ) from None


class Publisher:
    """Puts payloads on keys (JSON unless another ``encoding`` is given, e.g.
    ``zenoh.Encoding.APPLICATION_CDR``); one zenoh publisher per key, declared on first use."""

    def __init__(
        self, session: zenoh.Session, encoding: zenoh.Encoding = zenoh.Encoding.APPLICATION_JSON
    ) -> None:
        self._session = session
        self._encoding = encoding
        self._publishers: dict[str, zenoh.Publisher] = {}
        self.sent = 0

    def declare(self, key: str) -> zenoh.Publisher:
        """The publisher for ``key`` (declared now if new), e.g. to declare keys ahead of time."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._session.declare_publisher(key, encoding=self._encoding)
            self._publishers[key] = pub
        return pub

    def put(self, key: str, payload: bytes) -> None:
        self.declare(key).put(payload)
        self.sent += 1

    def any_subscriber(self) -> bool:
        """Whether a subscriber anywhere matches one of the declared keys (zenoh matching)."""
        # the runtime returns a MatchingStatus (its stub says bool): read either
        return any(
            bool(getattr(p.matching_status, "matching", p.matching_status))
            for p in self._publishers.values()
        )

    def close(self) -> None:
        for pub in self._publishers.values():
            pub.undeclare()
        self._publishers.clear()


class Received(tuple[str, bytes, float]):
    """``(key, payload, receive_time_s)``, and ``source``: the publisher's zenoh id
    ``"<zid>/<eid>"`` when the sample carries ``source_info``, else None; ``encoding``: the
    sample's encoding (e.g. ``application/json``, ``application/cdr``, ``zenoh/bytes``)."""

    source: str | None
    encoding: str | None

    def __new__(
        cls,
        key: str,
        payload: bytes,
        receive_time_s: float,
        source: str | None = None,
        encoding: str | None = None,
    ) -> Received:
        item = super().__new__(cls, (key, payload, receive_time_s))
        item.source = source
        item.encoding = encoding
        return item


def sample_source(sample: zenoh.Sample) -> str | None:
    """The publisher's id a sample names (``source_info``, set by the publisher), or None."""
    try:
        info = sample.source_info
        return None if info is None else f"{info.source_id.zid}/{info.source_id.eid}"
    except (AttributeError, zenoh.ZError):  # (an unstable API in zenoh 1.x)
        return None


class ReceiveQueue:
    """A bounded, thread-safe queue of ``(key, payload, receive_time_s)``.

    When full, the oldest entry is discarded and counted in ``overflowed`` (fresh poses matter more
    than old ones), so a flood cannot grow memory or block zenoh's thread.
    """

    def __init__(self, maxlen: int = 4096) -> None:
        if maxlen < 1:
            raise ValueError(f"queue length must be >= 1, got {maxlen}")
        self._items: deque[Received] = deque()
        self._maxlen = maxlen
        self._cond = threading.Condition()
        self.overflowed = 0

    def __call__(self, key: str, payload: bytes, receive_time_s: float) -> None:
        self.put(key, payload, receive_time_s)

    def put(
        self,
        key: str,
        payload: bytes,
        receive_time_s: float,
        source: str | None = None,
        encoding: str | None = None,
    ) -> None:
        """Queue one sample (the oldest is discarded, and counted, when full)."""
        with self._cond:
            if len(self._items) >= self._maxlen:
                self._items.popleft()
                self.overflowed += 1
            self._items.append(Received(key, payload, receive_time_s, source, encoding))
            self._cond.notify()

    def get(self, timeout_s: float | None = None) -> Received | None:
        """The oldest entry, waiting up to ``timeout_s``; None on timeout."""
        with self._cond:
            if not self._items and not self._cond.wait_for(lambda: bool(self._items), timeout_s):
                return None
            return self._items.popleft()

    def drain(self) -> list[Received]:
        """Everything queued now, oldest first, without waiting."""
        with self._cond:
            out = list(self._items)
            self._items.clear()
            return out

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class Subscriber:
    """Subscribes to a key expression; each sample -> ``handler(key, payload, receive_time_s)``.

    ``clock`` (seconds) stamps arrival; default wall time, the clock pose ``t`` is compared with.
    The handler runs on zenoh's thread: it must be quick (a :class:`ReceiveQueue` is, and gets
    the sample's source and encoding too).  An exception in it is counted in ``handler_errors``
    and the last one kept, never propagated.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        handler: Handler | ReceiveQueue,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self._handler = handler
        self._clock = clock
        self.received = 0
        self.handler_errors = 0
        self.last_error: BaseException | None = None
        self._sub = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now_s = self._clock()
        self.received += 1
        try:
            if isinstance(self._handler, ReceiveQueue):
                key, payload = str(sample.key_expr), sample.payload.to_bytes()
                encoding = str(sample.encoding)
                self._handler.put(key, payload, now_s, sample_source(sample), encoding)
            else:
                self._handler(str(sample.key_expr), sample.payload.to_bytes(), now_s)
        except Exception as exc:  # noqa: BLE001 - a bad handler must not kill zenoh's thread
            self.handler_errors += 1
            self.last_error = exc

    def close(self) -> None:
        self._sub.undeclare()
