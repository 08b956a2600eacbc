"""Reader for the paper's user-study logs (``../shared/data/paper_study_dev``).

The authors' ROS data logger (HJReachability/meta_fastrack, ``ros/src/data_logger``) wrote, per
run, ``pN_<cond>_<model>_positions.pkl`` and ``pN_<cond>_<model>_metrics.txt``:

* ``positions.pkl``: a Python 2 pickle (read with ``encoding="latin1"``) of a list of segments,
  one per robot leg; each segment is a list of dicts ``{"time": s, "human_position": array(x, y,
  z), "robot_position": array(x, y, z)}`` in the room frame (metres).  Each segment's clock starts
  again near 0 at the start of its leg.  In this study the person walks during the first leg and
  has (mostly) arrived by the second, where she stands or takes her last steps.
* ``metrics.txt``: one row per leg: time to collision (s, ``inf`` if none), the closest
  human-robot distance (m) and the leg's travel time (s), as the paper's own drone flew it.

A pickle can run any code when loaded, so it is read by :class:`_NumpyOnlyUnpickler`, which
resolves only numpy's array-reconstruction classes and refuses every other global; the result is
then checked for exactly the shape above.  The walk is the legs joined in order: leg k + 1 starts
one median sample interval after leg k's last sample (the logger's clock restarts per leg; the
gap between legs is not recorded).
"""

from __future__ import annotations

import io
import math
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: The only globals a study pickle may name: numpy's ndarray reconstruction (numpy 1 and 2 paths)
#: and ``_codecs.encode`` (str -> bytes, how Python 3 writes an array's buffer at protocol 2).
_ALLOWED_GLOBALS = {
    ("_codecs", "encode"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}
#: Larger than any study log (the biggest is about 60 kB); a bound on what is read into memory.
MAX_PICKLE_BYTES = 16 * 1024 * 1024
#: How a pickle of a list starts: the PROTO opcode (0x80, protocol 2+), or MARK + LIST ("(l",
#: protocol 0, the study logger's) or EMPTY_LIST ("]", protocol 1).
_PICKLE_HEADS = (b"\x80", b"(l", b"]")


class StudyFormatError(ValueError):
    """A study file wary refuses; the message names the file and what is wrong."""


@dataclass(frozen=True)
class StudyRun:
    """One run of the study: the person's and the paper's robot's positions, legs joined.

    ``t_s`` (N,), ``human_enu_m`` (N, 3), ``robot_enu_m`` (N, 3); ``leg_starts`` indexes the first
    sample of each leg.
    """

    t_s: np.ndarray
    human_enu_m: np.ndarray
    robot_enu_m: np.ndarray
    leg_starts: tuple[int, ...]


@dataclass(frozen=True)
class LegMetrics:
    """One row of ``metrics.txt``: what the paper's drone achieved on one leg."""

    time_to_collision_s: float
    min_distance_m: float
    travel_time_s: float


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Resolves numpy's array classes and nothing else (no builtins, no callables)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(f"refused global {module}.{name}")
        import importlib

        return getattr(importlib.import_module(module), name)


def looks_like_pickle(head: bytes) -> bool:
    """True if ``head`` (a file's first bytes) starts like a pickle of a list."""
    return head.startswith(_PICKLE_HEADS)


def _unpickle(p: Path) -> Any:
    size = p.stat().st_size
    if size > MAX_PICKLE_BYTES:
        raise StudyFormatError(f"{p}: {size} bytes, more than a study log ({MAX_PICKLE_BYTES})")
    data = p.read_bytes()
    try:
        return _NumpyOnlyUnpickler(io.BytesIO(data), encoding="latin1").load()
    except pickle.UnpicklingError as exc:
        what = "not a study log" if str(exc).startswith("refused") else "damaged pickle"
        raise StudyFormatError(f"{p}: {what}: {exc}") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError) as exc:
        raise StudyFormatError(f"{p}: damaged pickle: {type(exc).__name__}: {exc}") from None
    except (MemoryError, RecursionError) as exc:
        raise StudyFormatError(f"{p}: pickle too deep or too large: {type(exc).__name__}") from None


def _vec3(p: Path, leg: int, k: int, key: str, v: Any) -> np.ndarray:
    if not isinstance(v, np.ndarray) or v.dtype.kind != "f" or v.shape != (3,):
        raise StudyFormatError(f"{p}: leg {leg} sample {k}: {key} is not 3 floats")
    if not np.all(np.isfinite(v)):
        raise StudyFormatError(f"{p}: leg {leg} sample {k}: {key} is not finite")
    return np.asarray(v, dtype=np.float64)


def _leg(p: Path, leg: int, seg: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not isinstance(seg, list) or not seg:
        raise StudyFormatError(f"{p}: leg {leg} is not a non-empty list of samples")
    t, hum, rob = [], [], []
    for k, s in enumerate(seg):
        if not isinstance(s, dict) or not {"time", "human_position", "robot_position"} <= set(s):
            raise StudyFormatError(
                f"{p}: leg {leg} sample {k}: expected a dict with time, human_position, "
                "robot_position"
            )
        ts = s["time"]
        if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not math.isfinite(ts):
            raise StudyFormatError(f"{p}: leg {leg} sample {k}: time {ts!r} is not a finite number")
        t.append(float(ts))
        hum.append(_vec3(p, leg, k, "human_position", s["human_position"]))
        rob.append(_vec3(p, leg, k, "robot_position", s["robot_position"]))
    ta = np.asarray(t)
    bad = np.flatnonzero(np.diff(ta) < 0)
    if bad.size:
        raise StudyFormatError(f"{p}: leg {leg} sample {int(bad[0]) + 1}: time goes backwards")
    return ta, np.array(hum), np.array(rob)


def read_study_run(path: str | Path) -> StudyRun:
    """One ``positions.pkl``, validated, legs joined on one clock (module docstring)."""
    p = Path(path)
    obj = _unpickle(p)
    if not isinstance(obj, list) or not obj:
        raise StudyFormatError(f"{p}: not a study log: expected a non-empty list of legs")
    ts, hs, rs, starts = [], [], [], []
    n = 0
    for i, seg in enumerate(obj):
        t, h, r = _leg(p, i, seg)
        if ts:
            prev = ts[-1]
            step = float(np.median(np.diff(prev))) if prev.size > 1 else 0.1
            t = t - t[0] + prev[-1] + step
        starts.append(n)
        n += t.size
        ts.append(t)
        hs.append(h)
        rs.append(r)
    return StudyRun(np.concatenate(ts), np.concatenate(hs), np.concatenate(rs), tuple(starts))


#: The paper's robot has set off once it is this far from where it started (mocap jitter is mm).
ROBOT_MOVED_M = 0.03


def robot_start_s(run: StudyRun) -> float:
    """When the paper's drone set off, s after the run's first sample: the first sample with
    the robot more than ``ROBOT_MOVED_M`` (ground plane) from its first position (0 if never)."""
    d_m = np.hypot(*(run.robot_enu_m[:, :2] - run.robot_enu_m[0, :2]).T)
    moved = np.flatnonzero(d_m > ROBOT_MOVED_M)
    return float(run.t_s[moved[0]] - run.t_s[0]) if moved.size else 0.0


def read_leg_metrics(path: str | Path) -> list[LegMetrics]:
    """``metrics.txt``: one :class:`LegMetrics` per row (three numbers; ``inf`` allowed for the
    time to collision only)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise StudyFormatError(f"{p}: cannot read: {exc}") from None
    out = []
    for no, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        cells = line.split()
        if len(cells) != 3:
            raise StudyFormatError(f"{p}: line {no}: expected 3 numbers, got {len(cells)}")
        try:
            ttc, dmin, travel = (float(c) for c in cells)
        except ValueError:
            raise StudyFormatError(
                f"{p}: line {no}: not a number in {line.strip()[:60]!r}"
            ) from None
        if math.isnan(ttc) or not (math.isfinite(dmin) and math.isfinite(travel)):
            raise StudyFormatError(f"{p}: line {no}: non-finite distance or time")
        out.append(LegMetrics(ttc, dmin, travel))
    if not out:
        raise StudyFormatError(f"{p}: no rows")
    return out


def metrics_path(positions_path: str | Path) -> Path:
    """The ``metrics.txt`` beside a ``positions.pkl`` of the same run."""
    p = Path(positions_path)
    return p.with_name(p.name.replace("_positions.pkl", "_metrics.txt"))
