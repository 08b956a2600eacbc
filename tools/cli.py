"""The ``wary`` command: one entry point, one subcommand per job.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are imported only when their subcommand runs, so ``wary --help`` stays fast.  Errors that
users cause (bad files, bad flags) are raised as ``ValueError``/``OSError`` subclasses, printed as
one line with a non-zero exit; set ``WARY_DEBUG=1`` for the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import signal
import sys
from collections.abc import Sequence

# name -> (module, one-line summary).  A subcommand whose module is not present is not offered.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("tools.demo", "fly the whole system on this machine: SITL, companion, mocap bridge"),
    "predict": ("tools.predict_cli", "replay a walk through the confidence-aware predictor"),
    "eval": ("tools.eval_cli", "closed-loop lockstep evaluation: the paper's study"),
    "bench": ("tools.bench", "median timings of the predictor and planner on fixed problems"),
    "calibrate": ("calibration.cli", "compute the FaSTrack tracking-error bound E and controller"),
    "sitl": ("sitl.cli", "run the software-in-the-loop MAVLink quadrotor"),
    "companion": ("companion.cli", "the companion daemon: Zenoh poses in, MAVLink setpoints out"),
    "mocap-bridge": ("tools.bridge_cli", "publish poses on Zenoh from recordings or mocap"),
    "walkstats": ("tools.walkstats_cli", "recorded people vs the Monte-Carlo walkers: a table"),
}


def _available() -> dict[str, tuple[str, str]]:
    out = {}
    for name, (mod, summary) in SUBCOMMANDS.items():
        try:
            found = importlib.util.find_spec(mod) is not None
        except ModuleNotFoundError:
            found = False
        if found:
            out[name] = (mod, summary)
    return out


def build_parser(available: dict[str, tuple[str, str]]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wary",
        description=(
            "wary: a companion-computer program that flies a drone round the people in its room "
            "with a quantified collision probability (Fisac, Bajcsy et al., RSS 2018)."
        ),
        epilog="Run 'wary COMMAND --help' for the options of one command.",
    )
    parser.add_argument("--version", action="version", version="wary 0.1.0")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_mod, summary) in available.items():
        sub.add_parser(name, help=summary, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    available = _available()
    top = build_parser(available)
    if not args_list or args_list[0] not in available:
        if not args_list:
            top.print_help()
            return 2
        top.parse_args(args_list)  # prints help/version or a clear usage error and exits
        return 2
    name, rest = args_list[0], args_list[1:]
    module = importlib.import_module(available[name][0])
    parser = argparse.ArgumentParser(prog=f"wary {name}", description=available[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    args.command_line = "wary " + " ".join([name, *rest])  # for reports that quote the command
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        # started in the background of a non-interactive shell (`cmd &`, nohup, some CI runners)
        # a process inherits SIGINT ignored; SIGINT is our documented clean stop (the SITL prints
        # its counters, the companion lands), so take it back
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print(f"wary {name}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, KeyError) as exc:
        if os.environ.get("WARY_DEBUG"):
            raise
        msg = str(exc) if not isinstance(exc, KeyError) else f"missing key {exc}"
        print(f"wary {name}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
