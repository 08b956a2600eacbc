"""The MAVLink side of the SITL: pymavlink, MAVLink 2, UDP on loopback.  Transport, nothing more.

``MavlinkEndpoint`` owns one pymavlink connection and an ``Autopilot``; it turns incoming messages
into autopilot calls (commands, setpoints, parameters) and the autopilot's state into telemetry.
The pieces live in one module per capability, as MAVSDK has one plugin per capability:

- ``sitl.telemetry``: heartbeat (1 Hz, component 1, autopilot PX4, quadrotor, PX4 custom_mode),
  SYS_STATUS health bits, LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT, HOME_POSITION,
  EXTENDED_SYS_STATE, AUTOPILOT_VERSION; SET_MESSAGE_INTERVAL rates,
- ``sitl.commands``: COMMAND_LONG / COMMAND_INT -> COMMAND_ACK,
- ``sitl.offboard``: SET_POSITION_TARGET_LOCAL_NED,
- ``sitl.params``: the parameter protocol,
- ``sitl.signing``: MAVLink 2 signing.

Connection URLs are pymavlink's: ``udpin:127.0.0.1:PORT`` listens (clients send to us first; we
answer every client that has sent), ``udpout:127.0.0.1:14540`` sends to a client that listens there
(MAVSDK's ``udpin://0.0.0.0:14540``, the PX4 SITL convention).  The socket binds ``bind_host``,
127.0.0.1 unless told otherwise (``wary sitl --bind``): pymavlink's ``udpout`` socket would
otherwise take 0.0.0.0 at its first send and hear anyone on the network (issue 14).

Time is simulated time, passed in: ``step_to(t_s)`` reads what has arrived, advances the autopilot
to ``t_s`` and sends the telemetry due on the way.  A real-time runner (``sitl.runner``) calls it
with the wall clock; a lockstep driver calls it with its own clock.

Garbage never stops the vehicle: bytes that are not MAVLink, bad CRCs, messages for another system,
NaN or out-of-room setpoints, unknown commands, unsigned commands when signing is on - each is
refused as PX4 would (COMMAND_ACK with an error where a command is refused, silence otherwise) and
counted in ``counters``.
"""

from __future__ import annotations

import ipaddress
import math
import os
import socket
from typing import Any

from sitl import commands, signing, telemetry
from sitl.autopilot import Autopilot
from sitl.errors import SitlError
from sitl.offboard import SetpointRejected, decode_local_ned
from sitl.params import ParamTable, certificate_params, clean_id, encode_value, read_only_specs
from sitl.px4_modes import decode, mode_from_request
from sitl.telemetry import Home, StreamScheduler

MAX_DATAGRAMS_PER_POLL = 2000
DEFAULT_BIND_HOST = "127.0.0.1"  # the SITL is reachable from this machine only unless told


def mavutil_v2() -> Any:
    """pymavlink's ``mavutil`` set to MAVLink 2 (its wire version is chosen at import time)."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "1.0") != "2.0":
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil


def parse_url(url: str) -> tuple[str, str, int]:
    """``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` -> (scheme, host, port), or a clear error."""
    text = str(url).strip()
    scheme, sep, rest = text.partition(":")
    if not sep or scheme not in ("udpin", "udpout"):
        raise SitlError(f"MAVLink URL {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise SitlError(f"MAVLink URL {url!r}: expected {scheme}:HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise SitlError(f"MAVLink URL {url!r}: port {port_text!r} is not a number") from None
    if not 0 < port < 65536:
        raise SitlError(f"MAVLink URL {url!r}: port {port} is not in 1..65535")
    return scheme, host, port


def _is_loopback(host: str) -> bool:
    """True if ``host`` (an address or a name) is this machine's loopback; SitlError if unknown."""
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, UnicodeError, ValueError):
        raise SitlError(f"MAVLink host {host!r}: not an address this machine can resolve") from None


def check_bind(url: str, bind_host: str) -> None:
    """Refuse a URL that would expose the SITL beyond ``bind_host`` (the ``--bind`` address).

    ``udpin:HOST:PORT`` listens on HOST: it must be ``bind_host``.  ``udpout:HOST:PORT`` sends from
    ``bind_host``: a loopback source cannot reach another machine, so that needs ``--bind``."""
    scheme, host, _ = parse_url(url)
    bind_loopback = _is_loopback(bind_host)
    if scheme == "udpin" and host != bind_host and not (bind_loopback and _is_loopback(host)):
        raise SitlError(
            f"MAVLink {url}: listens on {host}, but the SITL binds {bind_host}; to listen there, "
            f"say so with --bind {host}"
        )
    if scheme == "udpout" and bind_loopback and not _is_loopback(host):
        raise SitlError(
            f"MAVLink {url}: {host} is not reachable from {bind_host} (the SITL binds the loopback "
            "address unless told otherwise); give --bind ADDRESS (this machine's address on that "
            "network, or 0.0.0.0)"
        )


class MavlinkEndpoint:
    """One MAVLink link to one autopilot (see module docstring)."""

    def __init__(
        self,
        autopilot: Autopilot,
        url: str,
        *,
        sign_key: bytes | None = None,
        system_id: int = 1,
        component_id: int = 1,
        home: Home | None = None,
        bind_host: str = DEFAULT_BIND_HOST,
    ) -> None:
        check_bind(url, bind_host)
        self.ap = autopilot
        self.url = url
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.home = home if home is not None else Home()
        self.streams = StreamScheduler(max_rate_hz=autopilot.sim.control_hz)
        self.params = ParamTable(
            autopilot.settings, read_only_specs(certificate_params(autopilot.sim.certificate))
        )
        self.counters = autopilot.counters
        self.signing_policy: signing.SigningPolicy | None = None
        self.clients: set[tuple[int, int]] = set()
        mavutil = mavutil_v2()
        try:
            self.conn = mavutil.mavlink_connection(
                url, source_system=self.system_id, source_component=self.component_id
            )
        except OSError as exc:
            raise SitlError(f"MAVLink {url}: cannot open ({exc.strerror or exc})") from None
        if not self.conn.udp_server:  # udpout: send from bind_host, not from every interface
            try:
                self.conn.port.bind((bind_host, 0))
            except OSError as exc:
                self.conn.close()
                raise SitlError(
                    f"MAVLink {url}: cannot bind {bind_host} ({exc.strerror or exc})"
                ) from None
        self.mav = self.conn.mav
        self.mav.robust_parsing = True
        if sign_key is not None:
            self.signing_policy = signing.SigningPolicy()
            signing.enable(self.conn, sign_key, self.signing_policy)
        self._param_queue: list[int] = []

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass

    def __enter__(self) -> MavlinkEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def local_port(self) -> int:
        return int(self.conn.port.getsockname()[1])

    @property
    def local_address(self) -> str:
        """``HOST:PORT`` the socket is bound to (getsockname)."""
        host, port = self.conn.port.getsockname()[:2]
        return f"{host}:{port}"

    # ------------------------------------------------------------------ time
    def step_to(self, t_s: float) -> None:
        """Handle what has arrived, then advance to ``t_s`` sending telemetry when it is due."""
        if not math.isfinite(t_s):
            raise SitlError(f"step_to: t_s must be finite, got {t_s}")
        self.poll()
        self._send_due()
        dt_phys = self.ap.sim.physics_dt_s
        while self.ap.t_s < t_s - 1e-9:
            target = min(t_s, max(self.streams.next_due_s(), self.ap.t_s + dt_phys))
            before = self.ap.t_s
            self.ap.advance_to(target)
            self._send_due()
            if self.ap.t_s <= before:
                break
        self._send_params()
        self._send_events()

    def _send_due(self) -> None:
        for m in self.streams.due(self.ap.t_s):
            self._send(telemetry.build(self.mav, m, self.ap, self.home))

    def _send(self, msg: Any) -> None:
        try:
            self.mav.send(msg)
        except OSError:
            self.counters["send_errors"] += 1

    def _send_events(self) -> None:
        while self.ap.events:
            ev = self.ap.events.popleft()
            self._send(self.mav.statustext_encode(ev.severity, ev.text.encode("ascii")[:50]))

    # ------------------------------------------------------------------ receive
    def poll(self) -> int:
        """Read and handle every datagram waiting on the socket; returns how many messages."""
        n = 0
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data = self.conn.recv()
            except OSError:
                self.counters["recv_errors"] += 1
                break
            if not data:
                break
            # A UDP datagram carries whole frames: bytes left over from the previous one are a
            # truncated frame, and must not swallow the next sender's datagram.
            if self.mav.buf_len() > 0:
                self.counters["truncated_frames"] += 1
                self._reset_parser()
            try:
                msgs = self.mav.parse_buffer(bytearray(data)) or []
            except Exception:  # noqa: BLE001 - a parser failure must never stop the vehicle
                self.counters["parser_errors"] += 1
                self._reset_parser()
                continue
            for msg in msgs:
                n += 1
                try:
                    self._handle(msg)
                except SitlError:
                    self.counters["bad_messages"] += 1
        return n

    def _reset_parser(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = 8  # HEADER_LEN_V1 + 2: wait for a header again
        mav.have_prefix_error = False

    def _for_us(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.system_id) and tc in (0, self.component_id)

    def _handle(self, msg: Any) -> None:
        t = msg.get_type()
        if t == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                self.counters["signing_refused"] += 1
            else:
                self.counters["bad_frames"] += 1
            return
        if t == "HEARTBEAT":
            self.clients.add((msg.get_srcSystem(), msg.get_srcComponent()))
            return
        if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == self.component_id:
            self.counters["own_echo"] += 1
            return
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_us(msg):
                self.counters["not_for_us"] += 1
                return
            self._handle_command(msg, t == "COMMAND_INT")
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if not self._for_us(msg):
                self.counters["not_for_us"] += 1
                return
            self._handle_setpoint(msg)
        elif t == "SET_MODE":
            if msg.target_system not in (0, self.system_id):
                self.counters["not_for_us"] += 1
                return
            main, sub = decode(msg.custom_mode)
            mode = mode_from_request(main, sub) if msg.base_mode & 1 else None
            if mode is None:
                self.counters["mode_unsupported"] += 1
            else:
                self.ap.set_mode(mode)
        elif t in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if not self._for_us(msg):
                self.counters["not_for_us"] += 1
                return
            self._handle_param(msg, t)
        elif t == "PING":
            if msg.target_system == 0:
                self._send(
                    self.mav.ping_encode(
                        msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                    )
                )
        elif t == "TIMESYNC":
            if msg.tc1 == 0:
                now_ns = int(max(self.ap.t_s, 0.0) * 1e9)
                self._send(self.mav.timesync_encode(now_ns, msg.ts1))
        elif t == "SETUP_SIGNING":
            if self._for_us(msg):
                self._handle_setup_signing(msg)
            else:
                self.counters["not_for_us"] += 1
        else:
            self.counters["ignored_messages"] += 1

    def _handle_setup_signing(self, msg: Any) -> None:
        """Provisioning (``sitl.signing.setup_signing_action``); no answer exists in MAVLink."""
        key = bytes(msg.secret_key)
        ts = int(msg.initial_timestamp)
        action = signing.setup_signing_action(
            self.signing_policy is not None, self.ap.armed, key, ts
        )
        self.counters[f"setup_signing_{action}"] += 1
        if action in ("enable", "change"):
            if self.signing_policy is None:
                self.signing_policy = signing.SigningPolicy()
            before = int(self.mav.signing.timestamp)
            signing.enable(self.conn, key, self.signing_policy)
            self.mav.signing.timestamp = max(int(self.mav.signing.timestamp), before, ts)
            text = b"signing key set" if action == "enable" else b"signing key changed"
        elif action == "disable":
            self.conn.disable_signing()
            self.signing_policy = None
            text = b"signing disabled"
        elif action == "refused_armed":
            text = b"signing key change refused: armed"
        else:
            return
        self._send(self.mav.statustext_encode(5, text))

    def _handle_command(self, msg: Any, is_int: bool) -> None:
        if is_int:
            params = (
                float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
                float(msg.x), float(msg.y), float(msg.z),
            )  # fmt: skip
        else:
            params = (
                float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
                float(msg.param5), float(msg.param6), float(msg.param7),
            )  # fmt: skip
        self.counters["commands"] += 1
        out = commands.handle(
            commands.Command(int(msg.command), params), self.ap, self.streams, self.home
        )
        if out.reason is not None:
            self.counters[out.reason] += 1
        self._send(
            self.mav.command_ack_encode(
                int(msg.command), int(out.result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        for m in out.send:
            if m == commands.MESSAGE_INTERVAL:
                mid = int(params[0])
                self._send(self.mav.message_interval_encode(mid, self.streams.interval_us(mid)))
            else:
                self._send(telemetry.build(self.mav, m, self.ap, self.home))

    def _handle_setpoint(self, msg: Any) -> None:
        try:
            sp = decode_local_ned(
                int(msg.coordinate_frame),
                int(msg.type_mask),
                (float(msg.x), float(msg.y), float(msg.z)),
                (float(msg.vx), float(msg.vy), float(msg.vz)),
                (float(msg.afx), float(msg.afy), float(msg.afz)),
                self.ap.settings.geofence,
            )
        except SetpointRejected as exc:
            self.counters[exc.reason] += 1
            self.counters["setpoints_refused"] += 1
            return
        self.ap.offboard_setpoint(sp)

    def _handle_param(self, msg: Any, t: str) -> None:
        if t == "PARAM_REQUEST_LIST":
            self._param_queue.extend(range(len(self.params)))
            return
        if t == "PARAM_REQUEST_READ":
            idx: int | None
            if msg.param_index >= 0:
                idx = msg.param_index if msg.param_index < len(self.params) else None
            else:
                idx = self.params.index_of(clean_id(msg.param_id))
            if idx is None:
                self.counters["unknown_param"] += 1
                return
            self._send_param(idx)
            return
        name = clean_id(msg.param_id)
        idx, reason = self.params.try_set(name, float(msg.param_value), int(msg.param_type))
        if reason is not None:
            self.counters[reason] += 1
        if idx is not None:
            self._send_param(idx)

    def _send_param(self, idx: int) -> None:
        spec, value = self.params.value(idx)
        self._send(
            self.mav.param_value_encode(
                spec.name.encode("ascii"),
                encode_value(spec, value),
                spec.param_type,
                len(self.params),
                idx,
            )
        )

    def _send_params(self) -> None:
        queue, self._param_queue = self._param_queue, []
        for idx in queue:
            self._send_param(idx)

    # ------------------------------------------------------------------ report
    def status_line(self) -> str:
        ap = self.ap
        p = ap.position_enu_m
        err = ap.sim.tracking_error_m
        refused = sum(
            v
            for k, v in self.counters.items()
            if k
            in (
                "bad_frames",
                "parser_errors",
                "setpoints_refused",
                "unknown_command",
                "command_denied",
                "bad_command_params",
            )
        )
        if self.signing_policy is not None:
            refused += self.signing_policy.refused_total
        fs = f" failsafe={ap.failsafe}" if ap.failsafe else ""
        return (
            f"t={ap.t_s:7.2f}s mode={ap.mode.name:<8} armed={'yes' if ap.armed else 'no '} "
            f"pos_enu=({p[0]:+.2f},{p[1]:+.2f},{p[2]:+.2f}) m "
            f"err=({err[0]:.3f},{err[1]:.3f},{err[2]:.3f}) m "
            f"viol={ap.sim.bound_violations} refused={refused}{fs}"
        )

    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = dict(self.counters)
        out["bound_violations"] = self.ap.sim.bound_violations
        out["saturated_control_steps"] = self.ap.sim.saturated_steps
        out["governor_limited_ticks"] = self.ap.governor_limited_ticks
        out["max_tracking_error_m"] = [float(x) for x in self.ap.sim.max_tracking_error_m]
        if self.signing_policy is not None:
            out["signing_refused_by_type"] = dict(self.signing_policy.refused)
            out["signing_refused_by_reason"] = dict(self.signing_policy.signature_refused)
        return out
