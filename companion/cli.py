"""``wary companion --config FILE``: the companion daemon (see docs/daemon.md).

Example (a SITL sending to 14540, a bridge connecting to 7447)::

    wary companion --make-key wary.key
    wary sitl --mavlink udpout:127.0.0.1:14540 --sign-key wary.key &
    wary companion --config demo --sign-key wary.key     # demo.toml: signing = "required"
    wary mocap-bridge --generate straight --connect tcp/127.0.0.1:7447

Ctrl-C (or SIGTERM) lands the vehicle, then exits; a second one exits without waiting for the
landing.  One status line per phase change on stdout; at the end a ``summary {json}`` line.
Diagnostics (warnings, the MAVLink peer, the supervisor) go through :mod:`logging` to stderr.

Nothing heavy is imported at module level (the daemon, pymavlink, zenoh, numba, scipy come in
``run`` once the arguments are good), so ``--help`` and a usage error answer at once.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from companion.errors import InputError

log = logging.getLogger(__name__)
# companion.config.CONFIG_DIR (tests/test_startup.py checks that they agree); importing
# companion.config for it would pull in pymavlink and zenoh before --help
CONFIG_DIR = Path(__file__).with_name("configs")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    shipped = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.toml")))
    parser.add_argument(
        "--config", metavar="FILE", help=f"daemon TOML (or a shipped one: {shipped}); required"
    )
    parser.add_argument("--mavlink", metavar="URL", help="override [mavlink] url")
    parser.add_argument(
        "--sign-key",
        "--signing-key",
        dest="sign_key",
        metavar="FILE",
        help="MAVLink 2 signing key file, 64 hex characters (override [mavlink] signing_key_file;"
        " the file wary sitl --sign-key reads; docs/signing.md)",
    )
    parser.add_argument(
        "--allow-unsigned",
        action="store_true",
        help='fly over an unsigned MAVLink link although the config says signing = "required" '
        "(warned: any process that reaches the link can then command the vehicle)",
    )
    parser.add_argument(
        "--make-key",
        metavar="FILE",
        help="write a new random signing key to FILE (mode 0600, never overwrites) and exit",
    )
    parser.add_argument(
        "--provision-key",
        metavar="FILE",
        help="send the key in FILE to the autopilot on --mavlink URL (SETUP_SIGNING; vehicle "
        "disarmed, over a trusted link; --sign-key: the key it signs with now), check that it "
        "signs with it, and exit",
    )
    parser.add_argument(
        "--provision-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="--provision-key: wait this long for each heartbeat (default %(default)s s)",
    )
    parser.add_argument(
        "--listen", action="append", default=[], metavar="EP", help="override [zenoh] listen"
    )
    parser.add_argument(
        "--connect", action="append", default=[], metavar="EP", help="override [zenoh] connect"
    )
    parser.add_argument("--log", metavar="FILE", help="override [log] path ('' for none)")
    parser.add_argument(
        "--recover-log",
        metavar="FILE",
        help="rewrite a flight log cut short (a killed daemon) as a finished MCAP file "
        "FILE-stem.recovered.mcap that every MCAP reader opens, and exit (docs/crash-restart.md)",
    )
    parser.add_argument(
        "--foxglove",
        nargs="?",
        const=8765,
        type=int,
        metavar="PORT",
        help="serve the live view over the Foxglove WebSocket protocol (default port 8765)",
    )
    parser.add_argument(
        "--places",
        metavar="FILE",
        help="override [places] file: the places people stood at, read at start and written at "
        "the end for the next flight ('' for none; docs/companion.md)",
    )
    parser.add_argument("--drone-id", metavar="ID", help="override drone_id")
    parser.add_argument(
        "--wait-for-person", type=float, metavar="S", help="override [flight] wait_for_person_s"
    )


def build_config(args: argparse.Namespace) -> Any:
    if not args.config:
        raise InputError("--config FILE is required (or --make-key FILE)")
    from companion.config import load_config, with_signing_key
    from companion.zenoh_io import ZenohSettings

    cfg = load_config(args.config)
    over: dict[str, Any] = {}
    if args.mavlink:
        from companion.mavlink.link import LinkSettings

        LinkSettings(url=args.mavlink)
        over["mavlink"] = dataclasses.replace(cfg.mavlink, url=args.mavlink)
    if getattr(args, "sign_key", None):
        over["mavlink"] = with_signing_key(over.get("mavlink", cfg.mavlink), args.sign_key)
    if args.listen or args.connect:
        over["zenoh"] = ZenohSettings(
            mode=cfg.zenoh.mode,
            listen=tuple(args.listen) or cfg.zenoh.listen,
            connect=tuple(args.connect) or cfg.zenoh.connect,
            multicast_scouting=cfg.zenoh.multicast_scouting,
            json5=cfg.zenoh.json5,
            config_file=cfg.zenoh.config_file,
        )
    if args.log is not None:
        over["log_path"] = args.log or None
    if args.foxglove is not None:
        if not 0 <= args.foxglove < 65536:
            raise InputError(f"--foxglove port must be 0-65535, got {args.foxglove}")
        over["foxglove_port"] = args.foxglove
    if args.places is not None:
        from companion.places_file import load_places

        over["places_file"] = args.places or None
        over["places_m"] = (
            tuple(map(tuple, load_places(args.places, cfg.scenario.room).tolist()))
            if args.places
            else ()
        )
    if args.drone_id is not None:
        from companion.messages import check_id

        check_id(args.drone_id, "--drone-id")
        over["drone_id"] = args.drone_id
    if args.wait_for_person is not None:
        if not args.wait_for_person >= 0:
            raise InputError(f"--wait-for-person must be >= 0 s, got {args.wait_for_person}")
        over["flight"] = dataclasses.replace(cfg.flight, wait_for_person_s=args.wait_for_person)
    return dataclasses.replace(cfg, **over)


def run(args: argparse.Namespace) -> int:
    from companion.mavlink.signing import make_key_file

    if getattr(args, "make_key", None):
        make_key_file(args.make_key)
        log.info("wrote a new MAVLink 2 signing key to %s (mode 0600); give the same file to "
                 "wary sitl --sign-key, or provision it on the autopilot (docs/signing.md)",
                 args.make_key)  # fmt: skip
        return 0
    if getattr(args, "provision_key", None):
        return _provision(args)
    if getattr(args, "recover_log", None):
        from companion.flightlog import recover_log

        src = Path(args.recover_log)
        dst = src.with_name(src.stem + ".recovered.mcap")
        info = recover_log(src, dst)
        state = "finished" if info.was_finished else "cut short"
        last = "none" if info.last_log_time_ns is None else f"{info.last_log_time_ns * 1e-9:.3f}"
        print(f"wary companion: {src} ({state}): {info.messages} messages, the last logged at "
              f"{last} s (wall clock), written to {dst}")  # fmt: skip
        return 0
    cfg = build_config(args)  # a key readable by others is warned about as it is read
    from companion.config import unsigned_problem
    from companion.daemon import Daemon

    unsigned = unsigned_problem(cfg.mavlink, args.config, bool(args.allow_unsigned))
    if unsigned:
        log.warning("%s", unsigned)
    # a thread that wakes for its setpoint tick should get the GIL within ~1 ms, not 5 ms
    sys.setswitchinterval(0.001)
    daemon = Daemon(cfg)

    def on_signal(signum: int, frame: Any) -> None:
        if daemon.stop_event.is_set():
            daemon.abort_event.set()
        daemon.stop_event.set()

    old_term = signal.signal(signal.SIGTERM, on_signal)
    old_int = signal.signal(signal.SIGINT, on_signal)
    try:
        return daemon.run()
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)


def _provision(args: argparse.Namespace) -> int:
    """``--provision-key FILE --mavlink URL [--sign-key CURRENT]`` (docs/signing.md)."""
    from companion.mavlink.link import LinkSettings
    from companion.mavlink.provision import provision
    from companion.mavlink.signing import load_key_file

    if not args.mavlink:
        raise InputError("--provision-key needs --mavlink URL (the autopilot's link)")
    LinkSettings(url=args.mavlink)
    new_key = load_key_file(args.provision_key)
    current = load_key_file(args.sign_key) if args.sign_key else None
    try:
        r = provision(args.mavlink, new_key, current, timeout_s=args.provision_timeout)
    except TimeoutError as exc:
        hint = ": is --sign-key the key the vehicle signs with now?" if current is not None else ""
        log.error("%s%s", exc, hint)
        return 1
    where = f"autopilot {r.autopilot.kind.value} system {r.autopilot.system_id}"
    if not r.ok:
        log.error("%s: %s", where, r.detail)
        return 1
    print(f"wary companion: {where} now signs with the key in {args.provision_key}", flush=True)
    return 0
