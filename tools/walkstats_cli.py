"""``wary walkstats``: recorded people and generated walkers side by side (issue 13, item 6).

Reads every recorded data set in ``../shared/data`` that holds people walking, generates
``tools.walkgen`` walkers on the paper study's own start and goal, draws the Monte-Carlo walkers
exactly as ``wary eval --monte-carlo`` does (``tools.montecarlo_eval.draw_trial`` then
``build_walk``, in the scenario's room), computes :func:`tools.walkstats.walk_statistics` on
each walk and prints a markdown table: one row per data set, columns the median and 90th
percentile across its walks of each statistic.  See ``docs/walkers.md``.

Which walks are used:

- ``paper_study_dev`` (``coffee/``, ``nocoffee/``): every ``*_positions.pkl``; segment 1 (the walk)
  with segment 2 appended after it (its clock restarts near 0, so it is shifted to follow
  segment 1 by one median sample interval).  Read with :func:`read_study_pickle`.
- pilot walks: the four bags (topic ``/vicon/hat/hat``).
- THÖR experiment 1 run 2: the file's goal-to-goal pieces lasting at least 4 s.
- ETH (``seq_eth``), hotel (``seq_hotel``), zara (``crowds_zara01-03``), univ (``students001``,
  ``students003``): whole tracks whose first and last points are at least 3 m apart and that last
  at least 4 s (people crossing the scene; not cut further).
"""

from __future__ import annotations

import argparse
import io
import math
import pickle
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tools.walkstats import (
    RATE_HZ,
    SMOOTH_S,
    STOP_MPS,
    WalkStatistics,
    WalkStatsError,
    summarise,
    walk_statistics,
)

Track = tuple[np.ndarray, np.ndarray]  # (t_s, xy_m)

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MIN_PIECE_S = 4.0
MIN_TRACK_CHORD_M = 3.0

# ----------------------------------------------------------------------- paper study pickles


def _numpy_reconstruct() -> Callable[..., Any]:
    try:
        from numpy._core.multiarray import _reconstruct  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core.multiarray import _reconstruct  # type: ignore[no-redef]
    return _reconstruct  # type: ignore[no-any-return]


class _ArraysOnly(pickle.Unpickler):
    """An unpickler that builds numpy arrays and nothing else (no other class can be named)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in (("numpy.core.multiarray", "_reconstruct"),
                              ("numpy._core.multiarray", "_reconstruct")):  # fmt: skip
            return _numpy_reconstruct()
        if module == "numpy" and name == "ndarray":
            return np.ndarray
        if module == "numpy" and name == "dtype":
            return np.dtype
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only numpy arrays")


def read_study_pickle(path: str | Path, both_segments: bool = True) -> Track:
    """One paper-study walk: (t_s from 0, human xy_m), segment 2 appended after segment 1.

    The file is a Python 2 pickle (latin-1) of a list of segments, each a list of dicts with
    ``time`` and ``human_position`` (x, y, z).  Segment 2's clock restarts near 0: it is shifted
    to start one median interval after segment 1 ends.  Raises ``ValueError`` naming the file on
    anything else.
    """
    p = Path(path)
    try:
        data = _ArraysOnly(io.BytesIO(p.read_bytes()), encoding="latin1").load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as exc:
        raise ValueError(f"{p}: not a paper-study positions pickle ({exc})") from None
    if not isinstance(data, list) or not data or not all(isinstance(s, list) for s in data):
        raise ValueError(f"{p}: expected a list of segments (lists of dicts)")
    segs: list[Track] = []
    for seg in data[: 2 if both_segments else 1]:
        if not seg:
            continue
        try:
            t = np.array([float(r["time"]) for r in seg], dtype=np.float64)
            xy = np.array([np.asarray(r["human_position"], dtype=np.float64)[:2] for r in seg])
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ValueError(f"{p}: a sample without time/human_position ({exc})") from None
        segs.append((t, xy))
    if not segs:
        raise ValueError(f"{p}: no samples")
    t, xy = segs[0]
    if len(segs) > 1:
        t2, xy2 = segs[1]
        step = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
        t = np.concatenate([t, t2 - t2[0] + t[-1] + step])
        xy = np.vstack([xy, xy2])
    return t - t[0], xy


# ------------------------------------------------------------------------------------ data sets


def _walkio_tracks(path: Path, keep: Callable[[Any], bool]) -> list[Track]:
    from tools.walkio import load_walks

    return [(w.t_s, w.xy_m) for w in load_walks(path) if keep(w)]


def _crossing(w: Any) -> bool:
    return bool(
        w.duration_s >= MIN_PIECE_S
        and float(np.linalg.norm(w.xy_m[-1] - w.xy_m[0])) >= MIN_TRACK_CHORD_M
    )


def recorded_sets(data_dir: str | Path = DEFAULT_DATA) -> list[tuple[str, list[Track]]]:
    """(label, tracks) for each recorded data set (the selection in the module docstring)."""
    d = Path(data_dir)
    if not d.is_dir():
        raise OSError(f"{d}: no data directory (the recorded walks are in ../shared/data)")
    out: list[tuple[str, list[Track]]] = []
    for cond in ("nocoffee", "coffee"):
        files = sorted((d / "paper_study_dev" / cond).glob("*_positions.pkl"))
        out.append((f"paper study {cond}", [read_study_pickle(f) for f in files]))
    bags = sorted((d / "pilot_walks_same_room").glob("*.bag"))
    out.append(("pilot walks", [t for b in bags for t in _walkio_tracks(b, lambda w: True)]))
    out.append(
        (
            "THÖR exp 1 (pieces >= 4 s)",
            _walkio_tracks(d / "thor" / "exp-1-run-2.csv", lambda w: w.duration_s >= MIN_PIECE_S),
        )
    )
    eu = d / "eth_ucy"
    scenes = {
        "ETH eth": [eu / "seq_eth" / "obsmat.txt"],
        "ETH hotel": [eu / "seq_hotel" / "obsmat.txt"],
        "UCY zara": sorted((eu / "ucy_and_hotel_2p5hz").glob("crowds_zara0*.txt")),
        "UCY univ": [eu / "ucy_and_hotel_2p5hz" / f"students00{i}.txt" for i in (1, 3)],
    }
    for label, paths in scenes.items():
        tracks = [t for p in paths for t in _walkio_tracks(p, _crossing)]
        out.append((f"{label} (tracks >= 3 m)", tracks))
    return out


def montecarlo_tracks(
    n: int, seed: int = 0, scenario: str = "paper-room"
) -> list[tuple[str, Track]]:
    """(kind, track) of Monte-Carlo trials 0..n-1 of ``seed``: the walks ``wary eval`` flies."""
    from companion.scenario import load_scenario
    from sitl.factory import load_vehicle_and_certificate
    from tools.montecarlo_eval import build_walk, draw_trial

    base = load_scenario(scenario)
    bound = load_vehicle_and_certificate()[1].bound_m
    out = []
    for i in range(n):
        trial = draw_trial(seed, i, base, bound)
        w = build_walk(trial, base.room)
        out.append((trial.kind, (w.t_s, w.xy_m)))
    return out


# ------------------------------------------------------------------------------------- the table

COLUMNS: tuple[tuple[str, str, str], ...] = (
    # (statistic, header, format)
    ("speed_median_mps", "speed median (m/s)", "{:.2f}"),
    ("speed_p90_mps", "speed p90 (m/s)", "{:.2f}"),
    ("speed_cv", "speed CV", "{:.2f}"),
    ("stopped_frac", "stopped (frac)", "{:.2f}"),
    ("heading_rate_median_dps", "heading rate median (deg/s)", "{:.0f}"),
    ("heading_rate_p90_dps", "heading rate p90 (deg/s)", "{:.0f}"),
    ("max_lateral_m", "max lateral (m)", "{:.2f}"),
    ("max_lateral_frac", "max lateral / length", "{:.2f}"),
    ("max_lateral_speed_mps", "max lateral speed (m/s)", "{:.2f}"),
    ("departure_ratio", "lateral speed / speed", "{:.2f}"),
    ("turn_backs", "turn-backs", "{:.1f}"),
)


def stats_of(tracks: Sequence[Track]) -> tuple[list[WalkStatistics], int]:
    """Statistics of each track, and how many were refused (too short, garbage)."""
    rows, refused = [], 0
    for t, xy in tracks:
        try:
            rows.append(walk_statistics(t, xy))
        except WalkStatsError:
            refused += 1
    return rows, refused


def _cell(vals: tuple[float, ...], fmt: str) -> str:
    return " / ".join("-" if math.isnan(v) else fmt.format(v) for v in vals)


def table(groups: Sequence[tuple[str, Sequence[Track]]]) -> str:
    """The markdown table: each cell "median / p90" across the group's walks."""
    head = "| walks | n | " + " | ".join(h for _, h, _ in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for label, tracks in groups:
        rows, refused = stats_of(tracks)
        n = f"{len(rows)}" + (f" (+{refused} too short)" if refused else "")
        if not rows:
            lines.append(f"| {label} | {n} |" + " - |" * len(COLUMNS))
            continue
        s = summarise(rows)
        lines.append(
            f"| {label} | {n} | " + " | ".join(_cell(s[k], f) for k, _, f in COLUMNS) + " |"
        )
    return "\n".join(lines) + "\n"


def paper_walker_tracks(kind: str, n: int, seed0: int = 0) -> list[Track]:
    """``tools.walkgen.walkers(kind, n, seed0)``: the paper study's start and goal and room."""
    from tools.walkgen import walkers

    return [(w.t_s, w.xy_m) for w in walkers(kind, n, seed0)]


def comparison(
    data_dir: str | Path = DEFAULT_DATA,
    n: int = 200,
    seed: int = 0,
    by_kind: bool = True,
    n_paper: int = 24,
) -> str:
    """Recorded data sets; walkgen walkers on the paper study's start and goal (``n_paper`` of
    ``straight`` and ``detour``, seed0 0); then the Monte-Carlo walkers (all, and per kind if
    ``by_kind``)."""
    groups: list[tuple[str, Sequence[Track]]] = list(recorded_sets(data_dir))
    if n_paper > 0:
        for kind in ("straight", "detour"):
            label = f"walkgen {kind}, paper start -> goal (seed0 0)"
            groups.append((label, paper_walker_tracks(kind, n_paper)))
    mc = montecarlo_tracks(n, seed)
    groups.append((f"Monte-Carlo walkers, all (seed {seed})", [tr for _, tr in mc]))
    if by_kind:
        for kind in sorted({k for k, _ in mc}):
            groups.append((f"MC {kind}", [tr for k, tr in mc if k == kind]))
    return table(groups)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default=str(DEFAULT_DATA), help="recorded data [../shared/data]")
    p.add_argument("-n", type=int, default=200, help="Monte-Carlo walkers [200]")
    p.add_argument("--seed", type=int, default=0, help="Monte-Carlo root seed [0]")
    p.add_argument("--no-by-kind", action="store_true", help="one row for all walkers")
    p.add_argument(
        "--n-paper", type=int, default=24, help="walkgen walkers on the paper's start/goal [24]"
    )
    p.add_argument(
        "--forecast",
        action="store_true",
        help="instead: how far the forecast's heading and speed are from where they then walk "
        "(tools/forecast_errors.py; docs/predict.md)",
    )


def forecast_comparison(data_dir: str | Path = DEFAULT_DATA, n: int = 200, seed: int = 0) -> str:
    """The forecast-error table (``tools.forecast_errors``) of the recorded sets and of the
    Monte-Carlo walkers (all, and per kind), with the predictor's default settings."""
    from companion.settings import PredictorSettings
    from tools.forecast_errors import forecast_table

    groups: list[tuple[str, Sequence[Track]]] = list(recorded_sets(data_dir))
    mc = montecarlo_tracks(n, seed)
    groups.append((f"Monte-Carlo walkers, all (seed {seed})", [tr for _, tr in mc]))
    for kind in sorted({k for k, _ in mc}):
        groups.append((f"MC {kind}", [tr for k, tr in mc if k == kind]))
    return forecast_table(groups, PredictorSettings())


def run(args: argparse.Namespace) -> int:
    if args.n < 1:
        raise ValueError(f"-n must be at least 1, got {args.n}")
    if args.forecast:
        print(f"<!-- {getattr(args, 'command_line', 'wary walkstats --forecast')} -->")
        print(forecast_comparison(args.data, args.n, args.seed), end="")
        return 0
    out = comparison(
        args.data, args.n, args.seed, by_kind=not args.no_by_kind, n_paper=max(0, args.n_paper)
    )
    print(
        f"<!-- {getattr(args, 'command_line', 'wary walkstats')}: per walk, repeats dropped, "
        f"resampled to {RATE_HZ:g} Hz, smoothed over {SMOOTH_S:g} s, moving = >= {STOP_MPS} m/s; "
        "cells are median / p90 across walks -->"
    )
    print(out, end="")
    return 0


__all__ = [
    "comparison",
    "montecarlo_tracks",
    "paper_walker_tracks",
    "read_study_pickle",
    "recorded_sets",
    "table",
]
