"""The ``wary`` command: one entry point, one subcommand per job.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are imported only when their subcommand runs, and import their heavy dependencies (numba,
scipy, zenoh, pymavlink, matplotlib) only inside ``run``, so ``wary --help``, ``wary COMMAND
--help`` and a usage error answer in well under a second.  Errors that users cause (bad files, bad
flags) are raised as ``ValueError``/``OSError`` subclasses, printed as one line
``wary COMMAND: error: ...`` on stderr (argparse's form for a usage error) with a non-zero exit;
set ``WARY_DEBUG=1`` for the traceback.  Diagnostics go through :mod:`logging` to stderr, one line
a record, from ``--log-level`` up (``wary --log-level DEBUG COMMAND`` or ``wary COMMAND
--log-level DEBUG``; tools/logsetup.py).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import re
import signal
import sys
from collections.abc import Sequence

from tools.logsetup import DEFAULT_LEVEL, add_log_level_argument, configure, level_name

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
    add_log_level_argument(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_mod, summary) in available.items():
        sub.add_parser(name, help=summary, add_help=False)
    return parser


def _leading_log_level(top: argparse.ArgumentParser, args_list: list[str]) -> tuple[str, list[str]]:
    """``wary --log-level LEVEL COMMAND ...``: the level given before the command (or the
    default) and the arguments after it; a bad level is the top parser's usage error."""
    if not args_list or not args_list[0].startswith("--log-level"):
        return DEFAULT_LEVEL, args_list
    head, sep, value = args_list[0].partition("=")
    if head != "--log-level":
        return DEFAULT_LEVEL, args_list
    if not sep:
        if len(args_list) < 2:
            top.error("argument --log-level: expected one argument")
        value, args_list = args_list[1], args_list[1:]
    try:
        return level_name(value), args_list[1:]
    except ValueError as exc:
        top.error(f"argument --log-level: {exc}")


#: A value that starts with '-' and is a number or a comma list of numbers.  argparse's own rule
#: knows only ``-1`` and ``-1.5``, so it took ``--start -1,2,0`` for an unknown option ``-1,2,0``.
_NEGATIVE_VALUE = re.compile(r"-\.?\d[\d.eE+\-]*(,-?\.?\d[\d.eE+\-]*)*")


def join_negative_values(parser: argparse.ArgumentParser, argv: Sequence[str]) -> list[str]:
    """``--opt -1,2,0`` as ``--opt=-1,2,0`` for each long option of ``parser`` that takes one
    value, so a negative number (or list) needs no ``=``; up to a ``--``, the rest as given."""
    one_value = {
        flag
        for action in parser._actions  # noqa: SLF001 - argparse lists its actions nowhere else
        if action.nargs is None and action.option_strings
        for flag in action.option_strings
        if flag.startswith("--")
    }
    out: list[str] = []
    items = list(argv)
    k = 0
    while k < len(items):
        tok = items[k]
        if tok == "--":
            return out + items[k:]
        if (tok in one_value and k + 1 < len(items)
                and _NEGATIVE_VALUE.fullmatch(items[k + 1])):  # fmt: skip
            out.append(f"{tok}={items[k + 1]}")
            k += 2
            continue
        out.append(tok)
        k += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    available = _available()
    top = build_parser(available)
    level, args_list = _leading_log_level(top, args_list)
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
    add_log_level_argument(parser)
    parser.set_defaults(log_level=level)
    args = parser.parse_args(join_negative_values(parser, rest))
    configure(args.log_level)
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
