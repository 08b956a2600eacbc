"""``wary sitl``: run the software-in-the-loop MAVLink quadrotor.

Example (MAVSDK listening on udpin://0.0.0.0:14540, as for PX4 SITL)::

    wary sitl --mavlink udpout:127.0.0.1:14540 --disturbance gusts

Prints one status line per wall second (mode, armed, position, tracking error, bound violations,
refused inputs); Ctrl-C (or SIGTERM) stops cleanly and prints the counters.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any

from sitl.autopilot import AutopilotSettings
from sitl.disturbance import DISTURBANCE_HELP
from sitl.factory import (
    DEFAULT_START_ENU_M,
    DEFAULT_VEHICLE,
    load_vehicle_and_certificate,
    make_autopilot,
    parse_vec3,
)
from sitl.mavlink_endpoint import DEFAULT_BIND_HOST, MavlinkEndpoint, check_bind
from sitl.reference import PAPER_ROOM, Geofence
from sitl.runner import RealTimeClock, run_realtime
from sitl.signing import load_key


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--vehicle",
        default=DEFAULT_VEHICLE,
        help=f"vehicle TOML file or built-in name (default {DEFAULT_VEHICLE})",
    )
    parser.add_argument(
        "--calibration",
        default=None,
        metavar="FILE",
        help="calibration artifact (tracking certificate); default: the shipped paper artifact",
    )
    parser.add_argument(
        "--mavlink",
        default="udpout:127.0.0.1:14540",
        metavar="URL",
        help="udpout:HOST:PORT (send to a listening client, e.g. MAVSDK udpin://0.0.0.0:14540) "
        "or udpin:HOST:PORT (listen); default udpout:127.0.0.1:14540",
    )
    parser.add_argument(
        "--bind",
        default=DEFAULT_BIND_HOST,
        metavar="ADDRESS",
        help="the address the SITL's socket binds (default %(default)s: reachable from this "
        "machine only); udpin:HOST needs --bind HOST, udpout to another machine needs this "
        "machine's address there or 0.0.0.0",
    )
    parser.add_argument(
        "--disturbance", default="none", metavar="SPEC", help=f"disturbance: {DISTURBANCE_HELP}"
    )
    parser.add_argument(
        "--sign-key",
        "--signing-key",
        dest="sign_key",
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing: file with the 32-byte secret as 64 hex characters "
        "(unsigned commands and setpoints are then refused; wary companion --make-key FILE "
        "writes one; docs/signing.md)",
    )
    parser.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        help="simulated seconds per wall second (default 1 = real time)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the disturbance (default 0)")
    parser.add_argument(
        "--start",
        default=",".join(f"{v:g}" for v in DEFAULT_START_ENU_M),
        metavar="X,Y,Z",
        help="start position, room frame ENU metres (default: the paper's robot start, on the "
        "floor); e.g. --start -0.27,2.24,0 (with or without =)",
    )
    parser.add_argument(
        "--geofence",
        default=None,
        metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
        help="room box in ENU metres; setpoints outside are refused "
        f"(default {PAPER_ROOM.describe()})",
    )
    parser.add_argument(
        "--failsafe-land-after",
        type=float,
        default=AutopilotSettings.failsafe_land_after_s,
        metavar="S",
        help="after offboard loss, hold this long before landing (default %(default)s s)",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after this many simulated seconds (default: run until Ctrl-C)",
    )
    parser.add_argument("--quiet", action="store_true", help="no status lines")


def run(args: argparse.Namespace) -> int:
    check_bind(args.mavlink, args.bind)
    key = load_key(args.sign_key) if args.sign_key else None
    vehicle, cert = load_vehicle_and_certificate(args.vehicle, args.calibration)
    settings = AutopilotSettings(failsafe_land_after_s=float(args.failsafe_land_after))
    if args.geofence:
        settings.geofence = Geofence.parse(args.geofence)
    settings.validate()
    start = parse_vec3(args.start, "--start")
    ap = make_autopilot(
        vehicle, cert, disturbance=args.disturbance, seed=args.seed, start_enu_m=start,
        settings=settings,
    )  # fmt: skip
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    old = signal.signal(signal.SIGTERM, on_signal)
    out = sys.stdout
    with MavlinkEndpoint(ap, args.mavlink, sign_key=key, bind_host=args.bind) as ep:
        clock = RealTimeClock(args.speedup, start_s=ap.t_s)
        print(
            f"wary sitl: vehicle {vehicle.name}, bound E = "
            f"{', '.join(f'{b:.3f}' for b in ap.sim.bound_m)} m, disturbance "
            f"{ap.sim.disturbance.describe()}, MAVLink {args.mavlink}"
            f"{' (signed)' if key else ' (UNSIGNED: anyone who reaches it can command it)'}, "
            f"bound to {ep.local_address}, speedup {args.speedup:g}",
            file=out,
            flush=True,
        )
        try:
            run_realtime(
                ep,
                clock,
                stop,
                status=None if args.quiet else (lambda line: print(line, file=out, flush=True)),
                duration_s=args.duration,
            )
        except KeyboardInterrupt:
            pass
        finally:
            signal.signal(signal.SIGTERM, old)
            print(f"wary sitl: stopped at t={ap.t_s:.2f}s", file=out, flush=True)
            print("wary sitl: counters " + json.dumps(ep.report(), sort_keys=True), file=out)
    return 0
