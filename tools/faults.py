"""Faults in the loop: pure models of what a real mocap stream and a real planner do wrong.

``wary eval`` (``tools/evaluate.py``) replays a walk as the pose stream a perfect mocap system
would deliver: every sample on time, exact, with its capture time stamp.  A :class:`FaultSettings`
turns that stream into the one a faulty system delivers (:func:`deliver_poses`), and draws which
replans overrun their period (:func:`plan_latency_s`).  Everything here is pure: randomness comes
only from the ``numpy.random.Generator`` handed in, so a seed reproduces a run.

The pose faults, applied in this order to the true samples (t_k, p_k), k = 0..N-1:

1. **mocap noise**: p_k + n_k, n_k ~ N(0, noise_sigma_m^2 I_2) (independent per axis and sample);
2. **identity swaps**: the tracker reports someone else for ``swap_s`` seconds: every sample with
   t_k in [a, a + swap_s) is replaced by p_k + swap_m (cos phi, sin phi), phi ~ U[0, 2 pi) drawn
   once per swap (another person walking ``swap_m`` from her).  Swaps start at the times
   ``swap_at_s`` and at the events of a Poisson process of rate ``swap_rate_hz``;
3. **dropouts**: a sample is lost with probability ``drop_prob`` (independent Bernoulli), and every
   sample inside a *burst* is lost.  Bursts start at ``burst_at_s`` (each ``burst_max_s`` long) and
   at the events of a Poisson process of rate ``burst_rate_hz`` (each U(0, burst_max_s] long);
4. **latency and jitter**: a sample captured at t_k arrives at t_k + latency_s + j_k,
   j_k ~ U[0, jitter_s], so the delay lies in [latency_s, latency_s + jitter_s] and a jitter larger
   than the sample interval reorders samples.  Samples are delivered in arrival order.

Time stamps.  A mocap system (Vicon, OptiTrack/NatNet, Qualisys) stamps each frame with its
*capture* time and the network delivers it late; ``wary mocap-bridge`` keeps that stamp
(docs/bridge.md).  So by default (``stamp = "capture"``) a delivered sample carries its true time
t_k, and the tracker can predict it forward.  ``stamp = "arrival"`` models a bridge that stamps on
receipt instead: the sample claims to be from its arrival time, so the person seems to be where she
was ``latency_s`` ago - the worse case, for comparison.

Planner overrun.  In the lockstep evaluation computation does not advance simulated time, so a slow
planner is modelled explicitly: each replan overruns with probability ``overrun_prob``, and the plan
computed at t then becomes available only at t + ``overrun_s`` (the pipeline keeps its current plan
meanwhile and starts no other replan: ``companion.pipeline.Pipeline.step``'s ``plan_latency_s``).

Wind beyond the calibrated bound is not here: it is ``--disturbance overload:F``
(``sitl.disturbance.Overload``, the optimal adversary with F times the calibrated bounds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import InputError

STAMPS = ("capture", "arrival")


@dataclass(frozen=True)
class FaultSettings:
    """Which faults, in units (seconds, metres, hertz, probabilities).  All off by default."""

    drop_prob: float = 0.0  # each sample lost with this probability
    burst_rate_hz: float = 0.0  # random dropout bursts per second (Poisson)
    burst_max_s: float = 2.0  # a random burst lasts U(0, burst_max_s]; a fixed one burst_max_s
    burst_at_s: tuple[float, ...] = ()  # fixed bursts starting at these times
    latency_s: float = 0.0  # every sample delivered this much late
    jitter_s: float = 0.0  # plus U[0, jitter_s]
    stamp: str = "capture"  # what time a delivered sample carries: capture (true) or arrival
    noise_sigma_m: float = 0.0  # Gaussian mocap noise per axis
    swap_rate_hz: float = 0.0  # random identity swaps per second (Poisson)
    swap_at_s: tuple[float, ...] = ()  # fixed swaps starting at these times
    swap_s: float = 0.25  # how long a swap lasts
    swap_m: float = 1.5  # how far from her the wrong position is
    overrun_s: float = 0.0  # an overrunning plan becomes available this much after it started
    overrun_prob: float = 1.0  # probability that a replan overruns (when overrun_s > 0)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "stamp":
                if v not in STAMPS:
                    raise InputError(f"pose stamp must be one of {', '.join(STAMPS)}, got {v!r}")
                continue
            values = v if isinstance(v, tuple) else (v,)
            for x in values:
                if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                    raise InputError(f"fault setting {f.name}: expected a finite number, got {x!r}")
                if x < 0:
                    raise InputError(f"fault setting {f.name} must be >= 0, got {x}")
        for name in ("drop_prob", "overrun_prob"):
            if getattr(self, name) > 1:
                raise InputError(f"fault setting {name} is a probability in [0, 1], got "
                                 f"{getattr(self, name)}")  # fmt: skip
        if self.burst_max_s <= 0 and (self.burst_rate_hz > 0 or self.burst_at_s):
            raise InputError("fault setting burst_max_s must be > 0 when there are bursts")
        if self.swap_s <= 0 and (self.swap_rate_hz > 0 or self.swap_at_s):
            raise InputError("fault setting swap_s must be > 0 when there are swaps")

    @property
    def any_pose_fault(self) -> bool:
        return bool(
            self.drop_prob or self.burst_rate_hz or self.burst_at_s or self.latency_s
            or self.jitter_s or self.stamp != "capture" or self.noise_sigma_m
            or self.swap_rate_hz or self.swap_at_s
        )  # fmt: skip

    def describe(self) -> str:
        """The non-default settings, e.g. ``drop_prob=0.2 latency_s=0.1`` (or ``none``)."""
        default = FaultSettings()
        parts = [
            f"{f.name}={getattr(self, f.name)}"
            for f in fields(self)
            if getattr(self, f.name) != getattr(default, f.name)
        ]
        return " ".join(parts) or "none"


@dataclass(frozen=True)
class DeliveredPoses:
    """The pose stream as delivered, in arrival order: arrival time, stamp the sample carries,
    position (room frame ENU, m); plus what the faults did (for the report and the tests)."""

    arrival_s: NDArray[np.float64]
    stamp_s: NDArray[np.float64]
    xy_m: NDArray[np.float64]
    dropped: int
    bursts_s: tuple[tuple[float, float], ...]  # (start, length) of every dropout burst
    swaps_s: tuple[tuple[float, float], ...]  # (start, length) of every identity swap
    swapped: int  # delivered samples at a wrong position


def poisson_events(
    rng: np.random.Generator, rate_hz: float, t0_s: float, t1_s: float
) -> list[float]:
    """Event times of a Poisson process of ``rate_hz`` on [t0_s, t1_s) (exponential gaps)."""
    out: list[float] = []
    if rate_hz <= 0:
        return out
    t = t0_s + float(rng.exponential(1.0 / rate_hz))
    while t < t1_s:
        out.append(t)
        t += float(rng.exponential(1.0 / rate_hz))
    return out


def dropout_bursts(
    fs: FaultSettings, rng: np.random.Generator, t0_s: float, t1_s: float
) -> list[tuple[float, float]]:
    """(start, length) of the dropout bursts: the fixed ones, then the random ones."""
    out = [(float(a), fs.burst_max_s) for a in fs.burst_at_s]
    for a in poisson_events(rng, fs.burst_rate_hz, t0_s, t1_s):
        out.append((a, fs.burst_max_s * (1.0 - float(rng.random()))))  # U(0, max]
    return out


def _in_windows(t: NDArray[np.float64], windows: list[tuple[float, float]]) -> NDArray[np.bool_]:
    m = np.zeros(t.shape, dtype=bool)
    for a, length in windows:
        m |= (t >= a) & (t < a + length)
    return m


def deliver_poses(
    fs: FaultSettings,
    t_s: NDArray[np.float64],
    xy_m: NDArray[np.float64],
    rng: np.random.Generator,
) -> DeliveredPoses:
    """The true samples (capture times ``t_s`` (N,), positions ``xy_m`` (N, 2)) as the faulty
    system delivers them (module docstring, steps 1-4)."""
    t = np.asarray(t_s, dtype=np.float64)
    xy = np.array(xy_m, dtype=np.float64, copy=True)
    if t.ndim != 1 or xy.shape != (t.size, 2):
        raise InputError(f"deliver_poses: t_s (N,) and xy_m (N, 2), got {t.shape}, {xy.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(xy))):
        raise InputError("deliver_poses: samples must be finite")
    if t.size > 1 and np.any(np.diff(t) < 0):
        raise InputError("deliver_poses: capture times must be non-decreasing")
    t0, t1 = (float(t[0]), float(t[-1])) if t.size else (0.0, 0.0)
    if fs.noise_sigma_m > 0:
        xy += rng.normal(0.0, fs.noise_sigma_m, xy.shape)
    swaps = [(float(a), fs.swap_s) for a in fs.swap_at_s]
    swaps += [(a, fs.swap_s) for a in poisson_events(rng, fs.swap_rate_hz, t0, t1)]
    swapped_mask = np.zeros(t.shape, dtype=bool)
    for a, length in swaps:
        phi = float(rng.uniform(0.0, 2.0 * math.pi))
        m = (t >= a) & (t < a + length)
        xy[m] += fs.swap_m * np.array([math.cos(phi), math.sin(phi)])
        swapped_mask |= m
    bursts = dropout_bursts(fs, rng, t0, t1)
    keep = ~_in_windows(t, bursts)
    if fs.drop_prob > 0:
        keep &= rng.random(t.size) >= fs.drop_prob
    delay = np.full(t.size, fs.latency_s)
    if fs.jitter_s > 0:
        delay += rng.uniform(0.0, fs.jitter_s, t.size)
    arrival = t + delay
    idx = np.nonzero(keep)[0]
    idx = idx[np.argsort(arrival[idx], kind="stable")]
    stamp = arrival[idx] if fs.stamp == "arrival" else t[idx]
    return DeliveredPoses(
        arrival_s=arrival[idx],
        stamp_s=stamp,
        xy_m=xy[idx],
        dropped=int(t.size - idx.size),
        bursts_s=tuple(bursts),
        swaps_s=tuple(swaps),
        swapped=int(np.count_nonzero(swapped_mask[idx])),
    )


def plan_latency_s(fs: FaultSettings, rng: np.random.Generator) -> float:
    """The simulated latency of one replan: ``overrun_s`` with probability ``overrun_prob``, else
    0 (the lockstep's instant plan)."""
    if fs.overrun_s <= 0 or fs.overrun_prob <= 0:
        return 0.0
    return fs.overrun_s if float(rng.random()) < fs.overrun_prob else 0.0


def _times(text: str, flag: str) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"{flag} {text!r}: expected times in seconds, e.g. 4.5,9") from None
    if not out:
        raise InputError(f"{flag} {text!r}: no times given")
    return out


def _number(text: str, flag: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{flag} {text!r}: expected a number") from None
    if not math.isfinite(v):
        raise InputError(f"{flag} {text!r}: expected a finite number")
    return v


_NUMBER_FLAGS = {
    "drop_prob": "--drop-prob", "burst_rate_hz": "--burst-rate-hz", "burst_max_s": "--burst-max-s",
    "latency_s": "--latency-s", "jitter_s": "--jitter-s", "noise_sigma_m": "--noise-sigma-m",
    "swap_rate_hz": "--swap-rate-hz", "swap_s": "--swap-s", "swap_m": "--swap-m",
    "overrun_s": "--overrun-s", "overrun_prob": "--overrun-prob",
}  # fmt: skip


def from_args(args: Any) -> FaultSettings:
    """The ``wary eval`` fault flags (``add_arguments``) as FaultSettings (InputError naming the
    flag if one is not a number or out of range)."""
    kw: dict[str, Any] = {}
    for name, flag in _NUMBER_FLAGS.items():
        v = getattr(args, name, None)
        if v is not None:
            kw[name] = _number(str(v), flag)
    if getattr(args, "burst_at", None):
        kw["burst_at_s"] = _times(args.burst_at, "--burst-at")
    if getattr(args, "swap_at", None):
        kw["swap_at_s"] = _times(args.swap_at, "--swap-at")
    if getattr(args, "pose_stamp", None) is not None:
        kw["stamp"] = args.pose_stamp
    try:
        return FaultSettings(**kw)
    except InputError as exc:  # name the flag, not the field
        text = str(exc)
        for name, flag in _NUMBER_FLAGS.items():
            text = text.replace(f"setting {name}", flag)
        raise InputError(text) from None


def reaction_settings(args: Any) -> dict[str, Any]:
    """The companion's reactions set by ``--on-escape`` and ``--reinit-ghost-s``, as
    ``PipelineSettings`` keywords (the pipeline validates them)."""
    out: dict[str, Any] = {"escape_reaction": getattr(args, "on_escape", None) or "widen"}
    ghost = getattr(args, "reinit_ghost_s", None)
    if ghost is not None:
        out["reinit_ghost_s"] = _number(str(ghost), "--reinit-ghost-s")
    return out


def add_arguments(p: Any) -> None:
    """The fault flags of ``wary eval`` (an argument group)."""
    g = p.add_argument_group("faults in the loop (docs/faults.md)")
    g.add_argument("--drop-prob", metavar="P", help="each pose lost with prob. P [0]")
    g.add_argument("--burst-rate-hz", metavar="HZ",
                   help="random dropout bursts per second [0]")  # fmt: skip
    g.add_argument("--burst-max-s", metavar="S",
                   help="random bursts last U(0, S]; fixed ones S [2]")  # fmt: skip
    g.add_argument("--burst-at", metavar="T[,T...]", help="dropout bursts starting at these times")
    g.add_argument("--latency-s", metavar="S", help="poses delivered S late [0]")
    g.add_argument("--jitter-s", metavar="S", help="plus U[0, S] of delay [0]")
    g.add_argument("--pose-stamp",
                   help="poses carry their capture (mocap) or arrival time [capture]")  # fmt: skip
    g.add_argument("--noise-sigma-m", metavar="M", help="Gaussian mocap noise [0]")
    g.add_argument("--swap-rate-hz", metavar="HZ", help="random identity swaps [0]")
    g.add_argument("--swap-at", metavar="T[,T...]", help="identity swaps starting at these times")
    g.add_argument("--swap-s", metavar="S", help="a swap lasts S [0.25]")
    g.add_argument("--swap-m", metavar="M", help="the wrong position is M away [1.5]")
    g.add_argument("--overrun-s", metavar="S",
                   help="an overrunning plan is available S after it started [0]")  # fmt: skip
    g.add_argument("--reinit-ghost-s", metavar="S",
                   help="reaction: keep a restarted track's old one S (0: off) [2]")  # fmt: skip
    g.add_argument("--overrun-prob", metavar="P",
                   help="probability that a replan overruns [1]")  # fmt: skip
