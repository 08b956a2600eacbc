"""``wary mocap-bridge``: publish people's poses on Zenoh from recordings, generators or mocap.

Sources (exactly one):

- ``--walk FILE``: any walk ``tools.walkio`` reads (walk CSV, ROS 1/2 bags with ``--topic``, ETH
  obsmat, UCY, THÖR; ``--fmt`` to force one); every person in it, or ``--person ID``;
- ``--generate SPEC``: a seeded walk from ``tools.walkgen`` (``straight``, ``detour:side=left``..);
- ``--natnet HOST`` / ``--motioncapture TYPE HOST``: live mocap (optional extras), rigid bodies
  mapped to person ids (``--body NAME=ID``), moved into the room frame (``--up``, ``--yaw-deg``,
  ``--offset`` or ``--mocap-config FILE``; see tools/mocap_live.py).

Time stamps.  Each message's ``t`` is the receiver-comparable wall clock: for a replay,
``t = T0 + (t_src - t_src0) / rate`` where T0 is the wall time the replay (or this loop of it)
started, t_src0 the file's first sample, and ``rate`` the ``--rate`` multiple; it is the time the
sample is *due*, so publishing jitter does not move it.  For live mocap ``t`` is the wall time
the frame arrived.  Looping continues the clock (loop k starts one sample period after loop k-1
ends), so time never goes backwards.  See docs/bridge.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import InputError
from companion.messages import PoseMessage, encode_pose, pose_key
from companion.zenoh_io import (
    DEFAULT_ENDPOINT,
    DEFAULT_TLS_ENDPOINT,
    Publisher,
    ZenohSettings,
    open_session,
)

log = logging.getLogger(__name__)
DEFAULT_Z_M = 1.7  # a walker's head, for walks recorded without height (pilot hats: 1.67 m)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_argument_group("source (one of)")
    one = src.add_mutually_exclusive_group(required=True)
    one.add_argument("--walk", metavar="FILE", help="a recorded walk (any format walkio reads)")
    one.add_argument("--generate", metavar="SPEC", help="a generated walk, e.g. straight, detour")
    one.add_argument("--natnet", metavar="HOST", help="OptiTrack NatNet server (extra: natnet)")
    one.add_argument(
        "--motioncapture",
        nargs=2,
        metavar=("TYPE", "HOST"),
        help="libmotioncapture: vicon, qualisys, vrpn, optitrack, ... (extra: motioncapture)",
    )
    one.add_argument(
        "--make-certs",
        metavar="DIR",
        help="write a throwaway lab CA and companion/bridge/viewer certificates to DIR and exit "
        "(docs/zenoh-security.md)",
    )
    src.add_argument("--fmt", help="walk file format (default: detected)")
    src.add_argument("--topic", help="bag topic of the person (default: the bag's only one)")
    src.add_argument("--person", help="publish only this person of the file")
    src.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    src.add_argument(
        "--id", help="publish the (one) person as this id (default: the file's id; generated: h0)"
    )
    src.add_argument(
        "--z",
        type=float,
        default=DEFAULT_Z_M,
        help=f"height for walks without z (m, {DEFAULT_Z_M})",
    )

    rep = parser.add_argument_group("replay")
    rep.add_argument("--rate", type=float, default=1.0, help="time multiple: 2 = twice as fast")
    how = rep.add_mutually_exclusive_group()
    how.add_argument("--loop", action="store_true", help="replay for ever (Ctrl-C stops)")
    how.add_argument("--once", action="store_true", help="replay once (the default)")
    rep.add_argument("--duration", type=float, help="stop after this many seconds")
    rep.add_argument("--quiet", action="store_true", help="no progress line on stderr")

    mc = parser.add_argument_group("live mocap frame")
    mc.add_argument("--mocap-config", metavar="TOML", help="[mocap] table: up_axis, yaw, bodies")
    mc.add_argument("--up", choices=("y", "z"), help="mocap up axis (Motive: y)")
    mc.add_argument("--yaw-deg", type=float, help="rotation about the room's z (deg)")
    mc.add_argument("--offset", nargs=3, type=float, metavar=("X", "Y", "Z"), help="metres")
    mc.add_argument("--body", action="append", default=[], metavar="NAME=ID", help="body -> id")
    mc.add_argument(
        "--mocap-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="client option: NatNet multicast=0|1, local=IP, command_port, data_port; "
        "motioncapture backend settings (mock: rigid_bodies=..., rate=...)",
    )

    z = parser.add_argument_group("zenoh")
    z.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="EP",
        help=f"endpoint to connect to (default {DEFAULT_ENDPOINT})",
    )
    z.add_argument("--listen", action="append", default=[], metavar="EP", help="endpoint to listen")
    z.add_argument(
        "--mode",
        default=None,
        choices=("peer", "client", "router"),
        help="zenoh mode [peer, or the --zenoh-config file's]",
    )
    z.add_argument("--multicast-scouting", action="store_true", help="find peers by multicast")
    z.add_argument("--zenoh-config", metavar="JSON5", help="a zenoh config file to start from")
    t = parser.add_argument_group("zenoh TLS with mutual authentication (docs/zenoh-security.md)")
    t.add_argument(
        "--tls-dir",
        metavar="DIR",
        help="certificates from --make-certs: DIR/ca.pem, DIR/bridge.pem, DIR/bridge.key "
        f"(the default endpoint becomes {DEFAULT_TLS_ENDPOINT})",
    )
    t.add_argument("--tls-ca", metavar="PEM", help="the lab CA certificate (overrides --tls-dir)")
    t.add_argument("--tls-cert", metavar="PEM", help="this bridge's certificate")
    t.add_argument("--tls-key", metavar="PEM", help="this bridge's private key")
    t.add_argument(
        "--cert-host",
        action="append",
        default=[],
        metavar="HOST",
        help="with --make-certs: another IP or DNS name of the companion (repeat)",
    )
    z.add_argument(
        "--wait-subscriber",
        type=float,
        default=10.0,
        metavar="S",
        help="wait up to S s for a subscriber before replaying (0: do not wait; default 10)",
    )


# -- pure pieces ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Schedule:
    """Samples of all people merged in time order; ``offset_s`` from the first sample."""

    offset_s: NDArray[np.float64]  # (N,)
    person: tuple[str, ...]  # (N,)
    p_room_m: NDArray[np.float64]  # (N, 3)
    period_s: float  # median sample interval (the gap between loops)
    skipped_same_time: int  # samples dropped because a person's time did not advance

    @property
    def span_s(self) -> float:
        return float(self.offset_s[-1]) if len(self.offset_s) else 0.0


def build_schedule(walks: Sequence[Any], default_z_m: float) -> Schedule:
    """Walks (person_id, t_s, xy_m, z_m) -> one time-ordered schedule.

    A person's sample whose time equals her previous one is skipped (a receiver would drop it
    as a duplicate); repeated *positions* at new times are kept, as recorded.
    """
    if not walks:
        raise InputError("no walks to publish")
    if not math.isfinite(default_z_m):
        raise InputError(f"--z must be finite, got {default_z_m}")
    t_all, ids, pos, skipped, dts = [], [], [], 0, []
    for w in walks:
        t = np.asarray(w.t_s, dtype=np.float64)
        keep = np.ones(t.size, dtype=bool)
        keep[1:] = np.diff(t) > 0
        skipped += int(np.count_nonzero(~keep))
        z = np.full(t.size, default_z_m) if w.z_m is None else np.asarray(w.z_m, dtype=np.float64)
        xyz = np.column_stack([np.asarray(w.xy_m, dtype=np.float64), z])[keep]
        t_all.append(t[keep])
        ids.extend([w.person_id] * int(np.count_nonzero(keep)))
        pos.append(xyz)
        if np.count_nonzero(keep) > 1:
            dts.append(np.diff(t[keep]))
    t_cat = np.concatenate(t_all)
    order = np.argsort(t_cat, kind="stable")
    t_sorted = t_cat[order]
    period_s = float(np.median(np.concatenate(dts))) if dts else 0.1
    return Schedule(
        offset_s=t_sorted - t_sorted[0],
        person=tuple(ids[i] for i in order),
        p_room_m=np.concatenate(pos)[order],
        period_s=period_s,
        skipped_same_time=skipped,
    )


def stamp_s(t0_wall_s: float, offset_s: float, rate: float) -> float:
    """The message time of a sample ``offset_s`` into the source, replayed from ``t0_wall_s``."""
    return t0_wall_s + offset_s / rate


def loop_start_offset_s(schedule: Schedule, loop_index: int) -> float:
    """Source-time offset at which loop ``loop_index`` begins (one period after the last)."""
    return loop_index * (schedule.span_s + schedule.period_s)


def progress_line(
    sent: int, total: int, t_s: float, span_s: float, loop_index: int, people: int, rate: float
) -> str:
    loop = f"  loop {loop_index + 1}" if loop_index else ""
    return (
        f"mocap-bridge: {sent}/{total} poses  {t_s:6.1f}/{span_s:.1f} s  "
        f"{people} people  x{rate:g}{loop}"
    )


# -- shell -----------------------------------------------------------------------------------


def tls_section(args: argparse.Namespace) -> dict[str, Any] | None:
    """``transport/link/tls`` for the --tls-* flags (mTLS, names verified); None without them.

    The bridge's certificate is presented when connecting and, with a tls/ --listen, when
    listening; file problems are reported by zenoh_io.check_tls when the session opens.
    """
    d = Path(args.tls_dir) if args.tls_dir else None
    ca = args.tls_ca or (str(d / "ca.pem") if d else None)
    cert = args.tls_cert or (str(d / "bridge.pem") if d else None)
    key = args.tls_key or (str(d / "bridge.key") if d else None)
    if ca is None and cert is None and key is None:
        return None
    if ca is None or cert is None or key is None:
        raise InputError("TLS needs --tls-dir, or all of --tls-ca, --tls-cert and --tls-key")
    tls: dict[str, Any] = {
        "root_ca_certificate": ca,
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "connect_certificate": cert,
        "connect_private_key": key,
    }
    if any(ep.startswith("tls/") for ep in args.listen):
        tls |= {"listen_certificate": cert, "listen_private_key": key}
    return tls


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    tls = tls_section(args)
    default = DEFAULT_ENDPOINT if tls is None else DEFAULT_TLS_ENDPOINT
    # a --zenoh-config file keeps its own endpoints unless --connect/--listen are given
    connect = tuple(args.connect) or ((default,) if not (args.listen or args.zenoh_config) else ())
    return ZenohSettings(
        mode=args.mode,
        listen=tuple(args.listen),
        connect=connect,
        multicast_scouting=True if args.multicast_scouting else None,
        json5={} if tls is None else {"transport/link/tls": tls},
        config_file=args.zenoh_config,
    )


def make_certs(args: argparse.Namespace, out: TextIO) -> int:
    """``--make-certs DIR``: tools.certs.make_lab_certs with the wall clock as issue time."""
    import datetime

    from tools.certs import DEFAULT_HOSTS, describe, make_lab_certs

    made = make_lab_certs(
        args.make_certs,
        datetime.datetime.now(datetime.UTC),
        hosts=tuple(dict.fromkeys((*DEFAULT_HOSTS, *args.cert_host))),
    )
    print(describe(made), file=out)
    return 0


def load_source_walks(args: argparse.Namespace) -> list[Any]:
    if args.walk:
        from tools.walkio import load_walks

        walks = load_walks(args.walk, fmt=args.fmt, topic=args.topic)
        if args.person is not None:
            walks = [w for w in walks if w.person_id == args.person]
            if not walks:
                raise InputError(f"{args.walk}: no person {args.person!r}")
        if args.id is not None:
            if len(walks) != 1:
                raise InputError(
                    f"--id renames one person; {args.walk} has {len(walks)} (--person)"
                )
            walks = [dataclasses.replace(walks[0], person_id=args.id)]
        return walks
    from tools.walkgen import generate

    return [generate(args.generate, seed=args.seed, person_id=args.id or "h0")]


class _Publishers:
    """Pose publishing with a sequence number per person, over a zenoh_io.Publisher."""

    def __init__(self, session: Any) -> None:
        self._pub = Publisher(session)
        self.seq: dict[str, int] = {}

    @property
    def sent(self) -> int:
        return self._pub.sent

    def declare(self, person_id: str) -> None:
        self._pub.declare(pose_key(person_id))
        self.seq.setdefault(person_id, 0)

    def publish(self, person_id: str, t_s: float, p: ArrayLike, q: Any = None) -> None:
        seq = self.seq.get(person_id, 0)
        self.seq[person_id] = seq + 1
        x, y, z = (float(v) for v in np.asarray(p, dtype=np.float64))
        self._pub.put(
            pose_key(person_id), encode_pose(PoseMessage(person_id, t_s, seq, (x, y, z), q))
        )

    def any_subscriber(self) -> bool:
        return self._pub.any_subscriber()

    def close(self) -> None:
        self._pub.close()


class Progress:
    """The bridge's progress line: redrawn in place (``\\r``) when ``err`` is a terminal;
    elsewhere (a pipe, a file, journald) an INFO record every ``every_s`` and at the end, so that
    no carriage return piles a whole replay into one line.  ``quiet``: nothing."""

    def __init__(self, err: TextIO, quiet: bool, every_s: float = 10.0) -> None:
        self.err = err
        self.quiet = quiet
        self.every_s = every_s
        self.tty = _isatty(err)
        self._last_s = -math.inf
        self._drawn = False  # a line is on the terminal without its newline

    def update(self, line: str, final: bool = False) -> None:
        if self.quiet:
            return
        if self.tty:
            print("\r" + line, end="\n" if final else "", file=self.err, flush=True)
            self._drawn = not final
            return
        now_s = time.monotonic()
        if final or now_s - self._last_s >= self.every_s:
            self._last_s = now_s
            log.info("%s", line)

    def end(self) -> None:
        """Finish a line drawn in place before another record is written below it."""
        if self._drawn:
            print(file=self.err, flush=True)
            self._drawn = False


def _isatty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (ValueError, AttributeError):  # closed, or a buffer without a file
        return False


def _wait_subscriber(pubs: _Publishers, timeout_s: float, err: TextIO, quiet: bool) -> None:
    if timeout_s <= 0:
        return
    deadline = time.monotonic() + timeout_s
    while not pubs.any_subscriber():
        if time.monotonic() > deadline:
            if not quiet:
                log.warning("no subscriber after %g s; publishing", timeout_s)
            return
        time.sleep(0.02)


def replay(
    schedule: Schedule,
    pubs: _Publishers,
    rate: float,
    loop: bool,
    duration_s: float | None,
    err: TextIO,
    quiet: bool,
    clock: Callable[[], float] = time.time,
) -> int:
    """Publish the schedule at ``rate`` (once or looping); returns the number of poses sent."""
    people = len(set(schedule.person))
    t0_wall_s = clock()
    started_s = time.monotonic()
    last_progress_s = 0.0
    progress = Progress(err, quiet)
    loop_index = 0
    n = len(schedule.offset_s)
    while True:
        base_s = loop_start_offset_s(schedule, loop_index)
        for i in range(n):
            off_s = base_s + float(schedule.offset_s[i])
            due_mono_s = started_s + off_s / rate
            if duration_s is not None and off_s / rate > duration_s:
                line = progress_line(
                    i, n, float(schedule.offset_s[i]), schedule.span_s, loop_index, people, rate
                )
                progress.update(line + "  (--duration reached)", final=True)
                return pubs.sent
            delay_s = due_mono_s - time.monotonic()
            if delay_s > 0:
                time.sleep(delay_s)
            pubs.publish(schedule.person[i], stamp_s(t0_wall_s, off_s, rate), schedule.p_room_m[i])
            now_s = time.monotonic()
            if not quiet and now_s - last_progress_s > 0.25:
                last_progress_s = now_s
                line = progress_line(
                    i + 1, n, float(schedule.offset_s[i]), schedule.span_s, loop_index, people, rate
                )
                progress.update(line)
        line = progress_line(n, n, schedule.span_s, schedule.span_s, loop_index, people, rate)
        progress.update(line, final=True)
        if not loop:
            return pubs.sent
        loop_index += 1


def run_live(args: argparse.Namespace, pubs: _Publishers, err: TextIO) -> int:
    from tools.mocap_live import (
        BodySample,
        load_mocap_config,
        parse_body_map,
        parse_options,
        run_motioncapture,
        run_natnet,
    )

    overrides: dict[str, Any] = {"up_axis": args.up, "yaw_deg": args.yaw_deg}
    if args.offset is not None:
        overrides["offset_m"] = args.offset
    if args.body:
        overrides["bodies"] = parse_body_map(args.body)
    if args.natnet and args.up is None and args.mocap_config is None:
        overrides["up_axis"] = "y"  # Motive streams Y-up by default
    cfg = load_mocap_config(args.mocap_config, overrides)
    options = parse_options(args.mocap_option)
    started_s = time.monotonic()
    lock = threading.Lock()  # NatNet calls back from two threads
    frames = [0]
    last = [0.0]
    seen: set[str] = set()
    progress = Progress(err, args.quiet)

    def on_frame(frame: list[BodySample]) -> None:
        with lock:
            publish_frame(frame)

    def publish_frame(frame: list[BodySample]) -> None:
        now_s = time.time()
        frames[0] += 1
        for body in frame:
            pid = cfg.person_for(body.name)
            if pid is None:
                continue
            seen.add(pid)
            p = cfg.transform.position(body.p_mocap_m)
            q = None if body.q_wxyz is None else tuple(cfg.transform.orientation(body.q_wxyz))
            if not np.all(np.isfinite(p)):
                continue  # a body the system lost reports NaN: nothing to publish
            pubs.publish(pid, now_s, p, q)
        if not args.quiet and time.monotonic() - last[0] > 0.5:
            last[0] = time.monotonic()
            rate_hz = frames[0] / max(1e-9, last[0] - started_s)
            progress.update(f"mocap-bridge: {frames[0]} frames  {rate_hz:5.1f} Hz  "
                            f"people {sorted(seen)}  sent {pubs.sent}")  # fmt: skip

    stop = threading.Event()

    def should_stop() -> bool:
        if args.duration is not None and time.monotonic() - started_s > args.duration:
            stop.set()
        return stop.is_set()

    if args.natnet:
        run_natnet(args.natnet, on_frame, should_stop, options)
    else:
        mtype, host = args.motioncapture
        run_motioncapture(mtype, host, on_frame, should_stop, options)
    progress.end()
    if not args.quiet:
        log.info("%d frames, sent %d", frames[0], pubs.sent)
    return pubs.sent


def run(args: argparse.Namespace) -> int:
    err: TextIO = sys.stderr
    if args.make_certs:
        return make_certs(args, sys.stdout)
    if args.cert_host:
        raise InputError("--cert-host goes with --make-certs")
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise InputError(f"--rate must be a positive multiple, got {args.rate}")
    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be > 0 s, got {args.duration}")
    live = bool(args.natnet or args.motioncapture)
    schedule = None if live else build_schedule(load_source_walks(args), args.z)
    session = open_session(zenoh_settings(args))
    pubs = _Publishers(session)
    try:
        if schedule is None:
            run_live(args, pubs, err)
        else:
            for pid in dict.fromkeys(schedule.person):
                pubs.declare(pid)
            _wait_subscriber(pubs, args.wait_subscriber, err, args.quiet)
            if schedule.skipped_same_time and not args.quiet:
                log.warning("skipped %d samples whose time did not advance",
                            schedule.skipped_same_time)  # fmt: skip
            replay(schedule, pubs, args.rate, args.loop, args.duration, err, args.quiet)
    finally:
        pubs.close()
        session.close()
    return 0
