"""``wary calibrate``: compute, inspect or estimate a FaSTrack tracking-error certificate."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

from calibration.errors import CalibrationError

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument(
        "--vehicle",
        metavar="NAME|FILE",
        help="built-in vehicle name or TOML file (default: paper-crazyflie)",
    )
    mode.add_argument("--check", metavar="FILE", help="print what an artifact holds")
    mode.add_argument(
        "--from-log",
        metavar="FILE",
        help="estimate the error box from a flight log (CSV, PX4 ULog or wary's MCAP)",
    )
    parser.add_argument("--out", metavar="FILE", help="artifact to write (.npz)")
    parser.add_argument(
        "--resolution",
        type=int,
        default=None,
        metavar="N",
        help="grid HJI solver on N x N cells (default 101; 0 skips the grid cross-check)",
    )
    parser.add_argument("--json", metavar="OUT", help="also write the summary as JSON")
    parser.add_argument(
        "--control-rate-hz",
        type=float,
        default=100.0,
        metavar="HZ",
        help="rate the controller is sampled at, zero-order hold (default 100)",
    )
    parser.add_argument(
        "--margin",
        type=float,
        default=None,
        metavar="M",
        help="with --from-log: relative margin on the largest observed error (default 0.25)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.check:
        return _check(args)
    if getattr(args, "from_log", None):
        from calibration.logfit import run_from_log

        return run_from_log(args)
    return _calibrate(args)


def _calibrate(args: argparse.Namespace) -> int:
    from calibration.artifact import save_certificate
    from calibration.calibrate import DEFAULT_RESOLUTION, compute_certificate
    from calibration.vehicle import load_vehicle

    vehicle = load_vehicle(args.vehicle or "paper-crazyflie")
    if not args.control_rate_hz > 0:
        raise CalibrationError("--control-rate-hz must be positive")
    resolution = DEFAULT_RESOLUTION if args.resolution is None else args.resolution
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=100, file=sys.stderr, unit="%", leave=False, desc="calibrating")

    def progress(stage: str, frac: float) -> None:
        if bar is not None:
            bar.set_description(stage)
            bar.n = max(bar.n, round(100 * frac))
            bar.refresh()

    t0 = time.perf_counter()
    try:
        cert = compute_certificate(
            vehicle,
            resolution=resolution,
            control_period_s=1.0 / args.control_rate_hz,
            progress=progress,
            workers=max(1, min(2, os.cpu_count() or 1)),
        )
    finally:
        if bar is not None:
            bar.close()
    wall_s = time.perf_counter() - t0
    cert.info["wall_s"] = wall_s
    if args.out:
        save_certificate(args.out, cert)
    summary = _summary(cert, wall_s)
    _print_summary(summary, args.out)
    if args.json:
        _write_json(args.json, summary)
    return 0


def _summary(cert: Any, wall_s: float | None) -> dict[str, Any]:
    m = cert.manifest()
    ratio = [float(b / c) for b, c in zip(cert.bound_m, cert.closed_form_m, strict=True)]
    cont_ratio = [
        float(b / c) for b, c in zip(cert.continuous_bound_m, cert.closed_form_m, strict=True)
    ]
    grid_ratio = [
        (float(b / c) if b == b else None)
        for b, c in zip(cert.grid_bound_m, cert.closed_form_m, strict=True)
    ]
    out = {
        "vehicle": m["vehicle"],
        "bound_m": m["bound_m"],
        "box_side_m": m["box_side_m"],
        "closed_form_m": m["closed_form_m"],
        "continuous_bound_m": m["continuous_bound_m"],
        "grid_bound_m": m["grid_bound_m"],
        "ratio_to_closed_form": ratio,
        "continuous_ratio_to_closed_form": cont_ratio,
        "grid_ratio_to_closed_form": grid_ratio,
        "residual": m["residual"],
        "control_period_s": m["control_period_s"],
        "wall_s": wall_s,
        "grid_cpu_s": {k: v.get("cpu_s") for k, v in m["info"].get("grid", {}).items()},
    }
    return out


def _print_summary(s: dict[str, Any], out: str | None) -> None:
    print(f"vehicle {s['vehicle']['name']}: tracking-error half-widths (|p - p_ref| <= E per axis)")
    print("axis   E (sampled)  ratio   E (continuous) ratio    grid E    ratio   closed form")
    for i, axis in enumerate("xyz"):
        g = s["grid_bound_m"][i]
        gr = s["grid_ratio_to_closed_form"][i]
        gtxt = f"{g:.6f}  {gr:.4f}" if g is not None else "   -         -  "
        print(
            f"  {axis}    {s['bound_m'][i]:.6f}  {s['ratio_to_closed_form'][i]:.4f}   "
            f"{s['continuous_bound_m'][i]:.6f}  {s['continuous_ratio_to_closed_form'][i]:.6f}  "
            f"{gtxt}  {s['closed_form_m'][i]:.6f}"
        )
    res = s["residual"]
    print(
        f"E (sampled) holds for the controller at {1.0 / s['control_period_s']:.0f} Hz; "
        f"box side 2E = {', '.join(f'{x:.4f}' for x in s['box_side_m'])} m"
    )
    print(f"grid residual max|dV/dt| = {res:.3g} m/s" if res is not None else "grid: skipped")
    low = [
        "xyz"[i]
        for i, g in enumerate(s["grid_bound_m"])
        if g is not None and g < s["continuous_bound_m"][i]
    ]
    if low:
        log.warning("grid bound below the exact bound on axis %s: the grid solve stopped before "
                    "its value settled (not used for the certificate)", ",".join(low))  # fmt: skip
    if s.get("wall_s") is not None:
        cpu = ", ".join(f"{k} {v:.1f} s" for k, v in s["grid_cpu_s"].items() if v is not None)
        print(f"wall time {s['wall_s']:.2f} s" + (f" (grid CPU time: {cpu})" if cpu else ""))
    if out:
        log.info("wrote %s", out)


def _write_json(path: str, obj: dict[str, Any]) -> None:
    try:
        Path(path).write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot write JSON ({exc.strerror})") from None


def _check(args: argparse.Namespace) -> int:
    from calibration.artifact import certificate_from_manifest, read_manifest

    path = Path(args.check)
    manifest, tables = read_manifest(path)
    cert = certificate_from_manifest(manifest, tables, path)
    print(f"artifact {path}: schema {manifest['schema']}")
    print("vehicle: " + ", ".join(f"{k}={v}" for k, v in cert.vehicle.to_dict().items()))
    summary = _summary(cert, manifest.get("info", {}).get("wall_s"))
    _print_summary(summary, None)
    for key, arr in sorted(tables.items()):
        print(f"table {key}: shape {arr.shape} {arr.dtype}")
    if args.json:
        _write_json(args.json, summary)
    return 0
