"""Empirical tracking-error box from a flight log: an ESTIMATE for autopilots that do not run our
controller (PX4's own position controller, say).  It is not a guarantee: a log shows only the
disturbances that happened, not the worst ones that could.

Inputs:

* our CSV log: a header with columns ``t,ref_x,ref_y,ref_z,x,y,z`` (seconds; metres, room frame
  ENU); other columns are ignored;
* wary's MCAP flight log (``companion/flightlog.py``, JSON messages): the measured position of
  ``/telemetry`` against the setpoint of ``/setpoint`` (both ``p``, room frame ENU), the setpoint
  held (zero-order) to each telemetry sample's log time, from the end of the takeoff to the
  landing (``/events``: ``phase ready``, ``phase landing``) while setpoints stream (a sample more
  than 0.2 s after the last setpoint is not counted); a log cut short by a killed writer is read
  to its last complete record;
* a PX4 ULog (``.ulg``, read with pyulog): measured ``vehicle_local_position.{x,y,z}`` against the
  setpoint ``trajectory_setpoint.position[0..2]`` (newer PX4) or
  ``vehicle_local_position_setpoint.{x,y,z}``, both in PX4's local NED frame, the setpoint held
  (zero-order) to each position sample's time.  The box is reported in the log's own axes
  (north, east, down); calibration is a leaf library and does no frame conversion.

The estimate per axis is ``(1 + margin) * max |p - p_ref|`` over the samples (margin 0.25 by
default), with the 99th percentile and the sample count beside it so a reader can judge.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from calibration.errors import CalibrationError

log = logging.getLogger(__name__)

CSV_COLUMNS = ("t", "ref_x", "ref_y", "ref_z", "x", "y", "z")
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: The flight log's channels of the measured position and of the setpoint (companion/flightlog).
MCAP_POSITION_TOPIC = "/telemetry"
MCAP_SETPOINT_TOPIC = "/setpoint"
#: The channel whose ``phase ready`` / ``phase landing`` events bound the flight measured.
MCAP_EVENTS_TOPIC = "/events"
#: A telemetry sample counts only this soon after a setpoint (the stream is 50 Hz): after the
#: stream stops (landing, a failsafe) the vehicle no longer tracks the last one.
MCAP_SETPOINT_HOLD_S = 0.2
DEFAULT_MARGIN = 0.25
MIN_SAMPLES = 10
NOT_A_GUARANTEE = (
    "ESTIMATE, NOT A GUARANTEE: this box covers only the errors this flight showed; "
    "worse disturbances or manoeuvres can exceed it"
)


@dataclass(frozen=True)
class LogEstimate:
    source: str
    frame: str
    axes: tuple[str, str, str]
    samples: int
    duration_s: float
    max_abs_m: NDArray[np.float64]
    p99_abs_m: NDArray[np.float64]
    margin: float

    @property
    def estimate_m(self) -> NDArray[np.float64]:
        return (1.0 + self.margin) * self.max_abs_m

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "empirical estimate",
            "guarantee": False,
            "note": NOT_A_GUARANTEE,
            "source": self.source,
            "frame": self.frame,
            "axes": list(self.axes),
            "samples": self.samples,
            "duration_s": self.duration_s,
            "max_abs_error_m": [float(x) for x in self.max_abs_m],
            "p99_abs_error_m": [float(x) for x in self.p99_abs_m],
            "margin": self.margin,
            "estimate_m": [float(x) for x in self.estimate_m],
        }


def estimate_from_errors(
    t_s: NDArray[np.float64],
    err_m: NDArray[np.float64],
    *,
    source: str,
    frame: str,
    axes: tuple[str, str, str],
    margin: float = DEFAULT_MARGIN,
) -> LogEstimate:
    """The estimate from aligned error samples (n, 3); rejects too few or non-finite samples."""
    if not 0.0 <= margin <= 10.0:
        raise CalibrationError(f"margin {margin}: must be in [0, 10]")
    err = np.asarray(err_m, dtype=float)
    t = np.asarray(t_s, dtype=float)
    if err.ndim != 2 or err.shape[1] != 3 or t.shape != (err.shape[0],):
        raise CalibrationError(f"{source}: expected n x 3 errors with n times")
    ok = np.all(np.isfinite(err), axis=1) & np.isfinite(t)
    err, t = err[ok], t[ok]
    if err.shape[0] < MIN_SAMPLES:
        raise CalibrationError(
            f"{source}: only {err.shape[0]} usable samples (need >= {MIN_SAMPLES} with finite "
            "setpoint and position)"
        )
    if np.any(np.diff(t) < 0):
        raise CalibrationError(f"{source}: time goes backwards")
    mag = np.abs(err)
    return LogEstimate(
        source=source,
        frame=frame,
        axes=axes,
        samples=int(err.shape[0]),
        duration_s=float(t[-1] - t[0]),
        max_abs_m=mag.max(axis=0),
        p99_abs_m=np.percentile(mag, 99.0, axis=0),
        margin=margin,
    )


def read_csv_log(path: Path, margin: float = DEFAULT_MARGIN) -> LogEstimate:
    """Our CSV log (columns t,ref_x,ref_y,ref_z,x,y,z; room frame ENU)."""
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames or []
            missing = [c for c in CSV_COLUMNS if c not in header]
            if missing:
                raise CalibrationError(
                    f"{path}: CSV log lacks column(s) {missing}; expected {','.join(CSV_COLUMNS)}"
                )
            rows = []
            for line_no, row in enumerate(reader, start=2):
                try:
                    rows.append([float(row[c]) for c in CSV_COLUMNS])
                except (TypeError, ValueError):
                    raise CalibrationError(
                        f"{path}:{line_no}: not a number in {[row.get(c) for c in CSV_COLUMNS]}"
                    ) from None
    except UnicodeDecodeError:
        raise CalibrationError(f"{path}: not a UTF-8 CSV file") from None
    except csv.Error as exc:  # e.g. a field beyond csv's field size limit
        raise CalibrationError(f"{path}: not readable as CSV ({exc})") from None
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read ({exc.strerror})") from None
    if not rows:
        raise CalibrationError(f"{path}: CSV log has no data rows")
    a = np.array(rows)
    return estimate_from_errors(
        a[:, 0],
        a[:, 4:7] - a[:, 1:4],
        source=str(path),
        frame="room ENU",
        axes=("x", "y", "z"),
        margin=margin,
    )


def read_ulog(path: Path, margin: float = DEFAULT_MARGIN) -> LogEstimate:
    """A PX4 ULog: local position against the position setpoint, NED (see module docstring)."""
    from pyulog import ULog  # type: ignore[import-untyped]

    topics = ["vehicle_local_position", "trajectory_setpoint", "vehicle_local_position_setpoint"]
    try:
        ulog = ULog(str(path), topics)
    except Exception as exc:  # pyulog raises several types for a bad file
        raise CalibrationError(f"{path}: not a readable PX4 ULog ({exc})") from None
    data = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    pos = data.get("vehicle_local_position")
    if pos is None or not all(k in pos for k in ("timestamp", "x", "y", "z")):
        raise CalibrationError(f"{path}: ULog has no vehicle_local_position x, y, z")
    sp = data.get("trajectory_setpoint")
    if sp is not None and all(f"position[{i}]" in sp for i in range(3)):
        sp_t = np.asarray(sp["timestamp"], dtype=float)
        sp_xyz = np.stack([np.asarray(sp[f"position[{i}]"], dtype=float) for i in range(3)], 1)
        sp_name = "trajectory_setpoint.position"
    else:
        sp = data.get("vehicle_local_position_setpoint")
        if sp is None or not all(k in sp for k in ("x", "y", "z")):
            raise CalibrationError(
                f"{path}: ULog has neither trajectory_setpoint.position nor "
                "vehicle_local_position_setpoint x, y, z"
            )
        sp_t = np.asarray(sp["timestamp"], dtype=float)
        sp_xyz = np.stack([np.asarray(sp[k], dtype=float) for k in ("x", "y", "z")], 1)
        sp_name = "vehicle_local_position_setpoint"
    p_t = np.asarray(pos["timestamp"], dtype=float)
    p_xyz = np.stack([np.asarray(pos[k], dtype=float) for k in ("x", "y", "z")], 1)
    if sp_t.size == 0 or p_t.size == 0:
        raise CalibrationError(f"{path}: ULog has no position or setpoint samples")
    order = np.argsort(sp_t, kind="stable")
    sp_t, sp_xyz = sp_t[order], sp_xyz[order]
    idx = np.searchsorted(sp_t, p_t, side="right") - 1  # latest setpoint at or before each sample
    use = idx >= 0
    err = p_xyz[use] - sp_xyz[idx[use]]
    est = estimate_from_errors(
        p_t[use] * 1e-6,
        err,
        source=f"{path} ({sp_name})",
        frame="PX4 local NED",
        axes=("north", "east", "down"),
        margin=margin,
    )
    return est


@dataclass
class _McapFlight:
    """What a flight log holds for the estimate: per topic (log time ns, p); every topic seen;
    the first ``phase ready`` and ``phase landing`` events (ns); why the stream ended early."""

    points: dict[str, list[tuple[int, list[float]]]]
    topics: set[str]
    ready_ns: int | None = None
    landing_ns: int | None = None
    cut: str = ""

    def note_event(self, t_ns: int, data: bytes) -> None:
        try:
            text = json.loads(data).get("text")
        except (ValueError, AttributeError):
            return  # an event is only a marker here; a damaged one marks nothing
        if text == "phase ready" and self.ready_ns is None:
            self.ready_ns = t_ns
        elif text == "phase landing" and self.landing_ns is None:
            self.landing_ns = t_ns


class McapRecords:
    """The records of an MCAP stream up to its footer or its first incomplete record (a killed
    writer's tail, a truncated copy); afterwards ``cut`` says why it stopped early ('' if not).
    Also used by tools/walkio.py to read flight logs as walks."""

    def __init__(self, fh: IO[bytes]) -> None:
        from mcap.stream_reader import StreamReader

        self._records = StreamReader(fh).records
        self.cut = ""

    def __iter__(self) -> Iterator[Any]:
        from mcap.records import Footer

        while True:
            try:
                r = next(self._records)
            except StopIteration:
                return
            except Exception as exc:  # noqa: BLE001 - mcap's types for a cut or damaged stream
                self.cut = " ".join(str(exc).split()) or type(exc).__name__
                return
            if isinstance(r, Footer):
                return
            yield r


def _mcap_flight(path: Path) -> _McapFlight:
    """Read the flight log at ``path`` to its last complete record."""
    from mcap.records import Channel, Message

    out = _McapFlight({MCAP_POSITION_TOPIC: [], MCAP_SETPOINT_TOPIC: []}, set())
    topics: dict[int, str] = {}
    with path.open("rb") as fh:
        records = McapRecords(fh)
        for r in records:
            if isinstance(r, Channel):
                topics[r.id] = r.topic
                out.topics.add(r.topic)
            elif isinstance(r, Message) and topics.get(r.channel_id) in out.points:
                p = _json_position(path, r.data)
                if p is not None:
                    out.points[topics[r.channel_id]].append((r.log_time, p))
            elif isinstance(r, Message) and topics.get(r.channel_id) == MCAP_EVENTS_TOPIC:
                out.note_event(r.log_time, r.data)
    out.cut = records.cut
    return out


def _json_position(path: Path, data: bytes) -> list[float] | None:
    """The ``p`` of a JSON log message (None when it has none: a velocity-only setpoint)."""
    try:
        p = json.loads(data).get("p")
    except (ValueError, AttributeError):
        raise CalibrationError(f"{path}: a flight-log message is not a JSON object") from None
    if p is None:
        return None
    if not (isinstance(p, list) and len(p) == 3):
        raise CalibrationError(f"{path}: a flight-log position is not [x, y, z]: {str(p)[:40]}")
    return [math.nan if v is None else float(v) for v in p]


def _sorted_points(pts: list[tuple[int, list[float]]]) -> tuple[NDArray[np.int64], NDArray[Any]]:
    pts = sorted(pts, key=lambda x: x[0])
    return np.array([t for t, _ in pts], dtype=np.int64), np.array([p for _, p in pts], float)


def _check_flight(path: Path, f: _McapFlight) -> None:
    missing = [k for k in (MCAP_POSITION_TOPIC, MCAP_SETPOINT_TOPIC) if not f.points[k]]
    why = f"truncated MCAP ({f.cut}); " if f.cut else ""
    if missing:
        raise CalibrationError(
            f"{path}: {why}no {' or '.join(missing)} positions (a wary flight log of a flight "
            f"has both); channels: {', '.join(sorted(f.topics)) or 'none'}"
        )
    if f.ready_ns is None:
        raise CalibrationError(f"{path}: {why}no 'phase ready' on {MCAP_EVENTS_TOPIC}: the "
                               "takeoff never ended, so nothing was flown to measure")  # fmt: skip
    if f.cut:
        log.warning("%s: cut short (%s); read up to its last complete record", path, f.cut)


def read_mcap_log(path: Path, margin: float = DEFAULT_MARGIN) -> LogEstimate:
    """wary's MCAP flight log: /telemetry position against the held /setpoint (room ENU), from
    the end of the takeoff to the landing, while setpoints stream (:data:`MCAP_SETPOINT_HOLD_S`)."""
    f = _mcap_flight(path)
    _check_flight(path, f)
    sp_t, sp_xyz = _sorted_points(f.points[MCAP_SETPOINT_TOPIC])
    p_t, p_xyz = _sorted_points(f.points[MCAP_POSITION_TOPIC])
    idx = np.searchsorted(sp_t, p_t, side="right") - 1  # latest setpoint at or before each
    end_ns = f.landing_ns if f.landing_ns is not None else np.iinfo(np.int64).max
    use = (idx >= 0) & (p_t >= int(f.ready_ns or 0)) & (p_t <= end_ns)
    # the setpoint is the reference only while it streams (not after a failsafe stopped it)
    use[use] = (p_t[use] - sp_t[idx[use]]) <= int(MCAP_SETPOINT_HOLD_S * 1e9)
    log.info("%s: %d of %d telemetry samples between takeoff and landing", path,
             int(use.sum()), use.size)  # fmt: skip
    return estimate_from_errors(
        (p_t[use] - p_t[0]) * 1e-9,
        p_xyz[use] - sp_xyz[idx[use]],
        source=f"{path} ({MCAP_POSITION_TOPIC} against {MCAP_SETPOINT_TOPIC})",
        frame="room ENU",
        axes=("x", "y", "z"),
        margin=margin,
    )


def read_log(path: str | Path, margin: float = DEFAULT_MARGIN) -> LogEstimate:
    """Dispatch on content: a ULog starts with the bytes 'ULog', an MCAP with its magic;
    anything else is read as CSV."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{p}: no such log file")
    try:
        with p.open("rb") as fh:
            magic = fh.read(8)
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read ({exc.strerror})") from None
    if magic[:4] == b"ULog":
        return read_ulog(p, margin)
    if magic == MCAP_MAGIC:
        return read_mcap_log(p, margin)
    return read_csv_log(p, margin)


def run_from_log(args: argparse.Namespace) -> int:
    margin = getattr(args, "margin", None)
    est = read_log(args.from_log, DEFAULT_MARGIN if margin is None else margin)
    print(NOT_A_GUARANTEE)
    print(f"log {est.source}: {est.samples} samples over {est.duration_s:.1f} s, frame {est.frame}")
    print("axis        max |err| m   p99 |err| m   estimate m (max x (1 + margin))")
    for i, axis in enumerate(est.axes):
        print(
            f"  {axis:<8}  {est.max_abs_m[i]:.4f}        {est.p99_abs_m[i]:.4f}        "
            f"{est.estimate_m[i]:.4f}"
        )
    print(f"margin {est.margin:.0%}; half-widths: |p - p_ref| <= estimate per axis")
    if getattr(args, "json", None):
        try:
            Path(args.json).write_text(json.dumps(est.to_dict(), indent=2) + "\n", "utf-8")
        except OSError as exc:
            raise CalibrationError(f"{args.json}: cannot write JSON ({exc.strerror})") from None
    if not math.isfinite(float(est.estimate_m.max())):
        raise CalibrationError("non-finite estimate")
    return 0
