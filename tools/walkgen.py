"""Seeded generators of human-like walks for the paper's three environments (``docs/walks.md``).

Each generator is a pure function of its arguments and a seed (an ``int`` or a
``numpy.random.Generator``, which it consumes) and returns a :class:`tools.walkio.Walk` sampled at
``rate_hz`` (20 Hz by default), with ``t_s[0] = 0``:

- :func:`straight`: start to goal, the paper's complete-model environment;
- :func:`detour`: the same, round an obstacle only the walker knows about (the coffee spill);
- :func:`triangle`: to goal a, to goal b, then back to the start (an unknown goal);
- :func:`turn_away`: towards the goal, then turning back or sideways (``wary predict``'s demo);
- :func:`generate` parses short specs ("straight", "detour", "triangle", "turn-away", with options)
  and :func:`walkers` gives ``n`` reproducible walkers ("16 walkers" is the same list every time).

The walker model (one :class:`WalkerStyle` drawn per walker):

- Trip speed.  The walker's average speed from leaving to arriving, ``trip_speed_mps`` =
  0.35 + 0.15 * U^(1/3) with U uniform: range 0.35-0.50 m/s, median 0.469 m/s (indoor walkers in the
  paper's room), measured as :func:`walk_stats` measures recorded walks: distance / time
  between leaving 0.1 m of the start and arriving within 0.1 m of the goal.  The cruise speed v_c
  is solved for (secant on the simulated walk) so that this equals the drawn trip speed; it comes
  out at 0.87-1.19 x the trip speed (16 paper-room walkers).
- Speed along the path.  v(t) = min(v_c * (1 + f * n(t)) * ramp(t), v_cap(s), v(t - dt) + a dt):
  ``ramp`` is a smoothstep over ``ramp_up_s`` (gait initiation, 1.2-3.2 s), n(t) an Ornstein-
  Uhlenbeck process (unit variance, 1.5 s, low-passed at 0.5 s so speed stays smooth),
  f = 8-16 %.  v_cap(s) is the curvature limit sqrt(a_lat / kappa(s)) and the stop at the path's
  end, propagated backwards with the walker's deceleration a_dec = 0.15-0.35 m/s^2
  (v_cap = sqrt(v_cap(s + ds)^2 + 2 a_dec ds)), so she slows before corners and stops at the goal.
- Sway.  A lateral offset along the path's normal, A sin(phi) + w(t): phi advances at the gait's
  lateral-sway frequency, (0.28 + 0.60 * trip speed) Hz times 0.85-1.15 (0.46-0.70 Hz at
  0.3-0.7 m/s, +-15 %),
  scaled by v / v_c (no sway when standing), A = 1.5-7.5 cm; w(t) a slow OU wander (6-16 cm,
  4 s, low-passed).  Both taper to zero within 0.4 m of each end so the walk starts and stops
  exactly on its points, and are squeezed smoothly (tanh) so that she keeps 5 cm from the walls.
  Measured on the paper study's own walks and the pilot walks (docs/walkers.md: heading rate,
  largest lateral departure and lateral speed).  Standing (dwells) keeps a postural sway of
  about 2 mm, so a standing walker never produces the identical consecutive samples that a
  mocap logger's repeats would.
- Detours leave the line no more steeply than a cos^2 flank 1.5 times as long as the deviation
  (46 deg at its steepest, as the coffee walkers); a leg too short for the drawn deviation gets
  a smaller one, never less than the obstacle needs.

Walks must stay inside ``room`` (default: the paper's room); a start or goal outside it, or a walk
that would leave it, is a ``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.grid import Room
from companion.scenario import Scenario
from tools.walkio import Walk, drop_repeats, load_walks

SeedLike = int | np.random.Generator

PAPER_ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)
PAPER_START_M = (1.61, -1.02)
PAPER_GOAL_M = (-0.17, 2.60)
PAPER_GOAL_B_M = (-2.0, 0.78)  # the triangle's second known goal (paper-triangle scenario)
DEFAULT_RATE_HZ = 20.0
#: Recorded detours leave the straight line by 0.7 to 1.5 m; generated ones draw from this range.
DETOUR_DEVIATION_RANGE_M = (0.85, 1.35)
_DETOUR_WIDTH_PER_DEV = 1.5  # a detour's cos^2 flank is this many times its deviation long

_DT_S = 0.01  # integration step, 100 Hz (output is interpolated to rate_hz)
_DS_M = 0.01  # path discretisation
_TAPER_M = 0.4  # sway fades in/out over this distance from each end of a leg
_WANDER_TAU_S = 4.0  # the lateral wander's correlation time (OU)
#: Sway and wander keep her this far from the walls (squeezed smoothly, never clipped).
WALL_CLEARANCE_M = 0.05


@dataclass(frozen=True)
class WalkerStyle:
    """One walker's gait: drawn by :func:`draw_style`, fixed through her walk."""

    trip_speed_mps: float
    ramp_up_s: float
    decel_mps2: float
    accel_mps2: float
    lateral_accel_mps2: float
    speed_fluct_frac: float
    sway_amp_m: float
    sway_freq_hz: float
    wander_sd_m: float
    dwell_s: float

    def __post_init__(self) -> None:
        if not (0.05 <= self.trip_speed_mps <= 2.5):
            raise ValueError(f"trip speed {self.trip_speed_mps} m/s outside [0.05, 2.5] m/s")


def _rng(seed: SeedLike) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise TypeError(f"seed must be an int or a numpy Generator, got {type(seed).__name__}")
    return np.random.default_rng(int(seed))


def draw_style(rng: np.random.Generator, speed_mps: float | None = None) -> WalkerStyle:
    """Draw one walker's :class:`WalkerStyle` (``speed_mps`` fixes her trip speed)."""
    u = rng.random(10)
    trip = 0.35 + 0.15 * u[0] ** (1.0 / 3.0) if speed_mps is None else float(speed_mps)
    return WalkerStyle(
        trip_speed_mps=trip,
        ramp_up_s=1.2 + 2.0 * u[1],
        decel_mps2=0.15 + 0.20 * u[2],
        accel_mps2=0.40 + 0.20 * u[3],
        lateral_accel_mps2=0.30 + 0.20 * u[4],
        speed_fluct_frac=0.08 + 0.08 * u[5],
        sway_amp_m=0.015 + 0.060 * u[6],
        sway_freq_hz=(0.28 + 0.60 * trip) * (0.85 + 0.30 * u[7]),
        wander_sd_m=0.06 + 0.10 * u[8],
        dwell_s=0.5 + 1.0 * u[9],
    )


# ------------------------------------------------------------------------------------------ paths


@dataclass(frozen=True)
class _Path:
    """A dense polyline: points (M, 2) every ~_DS_M, arclength s, unit normals, speed cap."""

    pts: np.ndarray
    s: np.ndarray
    normal: np.ndarray
    kappa: np.ndarray
    offset_gain: np.ndarray  # lateral sway/wander allowed along s (small in tight turns)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])


def _make_path(points: np.ndarray) -> _Path:
    pts = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-12])
    pts = pts[keep]
    if len(pts) < 2:
        raise ValueError("a walk leg needs distinct start and end points")
    # resample uniformly
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s_raw = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(math.ceil(s_raw[-1] / _DS_M)) + 1)
    s = np.linspace(0.0, s_raw[-1], n)
    pts = np.column_stack([np.interp(s, s_raw, pts[:, 0]), np.interp(s, s_raw, pts[:, 1])])
    tang = np.gradient(pts, s, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1), 1e-12)[:, None]
    normal = np.column_stack([-tang[:, 1], tang[:, 0]])
    dtheta = np.gradient(np.unwrap(np.arctan2(tang[:, 1], tang[:, 0])), s)
    kappa = np.abs(dtheta)
    # An offset along the normal of a bend of radius R changes the radius to R -/+ offset: in a
    # tight turn it would fold the walk over.  Fade sway and wander out where the path bends
    # (gain 1 / (1 + (kappa R0)^2), R0 = 0.5 m), smoothed over 0.5 m so the offset stays smooth.
    gain = 1.0 / (1.0 + (kappa * 0.5) ** 2)
    k = max(1, int(round(0.5 / max(s[1] - s[0], 1e-9)))) | 1
    if len(gain) > k:
        padded = np.pad(gain, k // 2, mode="edge")
        gain = np.minimum(gain, np.convolve(padded, np.ones(k) / k, mode="valid"))
        gain = np.convolve(np.pad(gain, k // 2, mode="edge"), np.ones(k) / k, mode="valid")
    return _Path(pts=pts, s=s, normal=normal, kappa=kappa, offset_gain=gain)


def _fillet(a: np.ndarray, corner: np.ndarray, b: np.ndarray, radius_m: float) -> np.ndarray:
    """Polyline a -> corner -> b with the corner rounded by a circular arc of ``radius_m``."""
    u1 = (corner - a) / np.linalg.norm(corner - a)
    u2 = (b - corner) / np.linalg.norm(b - corner)
    turn = math.atan2(u1[0] * u2[1] - u1[1] * u2[0], float(u1 @ u2))
    if abs(turn) < 1e-6:
        return np.array([a, b])
    if abs(abs(turn) - math.pi) < 1e-6:  # U-turn: a half circle beyond the corner
        n = np.array([-u1[1], u1[0]])
        centre = corner + n * radius_m
        ang = np.linspace(0.0, math.pi, 40)
        arc = centre - np.outer(np.cos(ang), n) * radius_m + np.outer(np.sin(ang), u1) * radius_m
        return np.vstack([a, arc, b])
    d = radius_m * math.tan(abs(turn) / 2.0)
    d = min(d, 0.45 * float(np.linalg.norm(corner - a)), 0.45 * float(np.linalg.norm(b - corner)))
    r = d / math.tan(abs(turn) / 2.0)
    p1 = corner - u1 * d
    n1 = np.array([-u1[1], u1[0]]) * math.copysign(1.0, turn)
    centre = p1 + n1 * r
    a1 = math.atan2(*(p1 - centre)[::-1])
    a2 = a1 + turn
    ang = np.linspace(a1, a2, 30)
    arc = centre + r * np.column_stack([np.cos(ang), np.sin(ang)])
    return np.vstack([a, arc, b])


# ------------------------------------------------------------------------------------- integrator


def _speed_cap(path: _Path, style: WalkerStyle) -> np.ndarray:
    """Curvature limit, then the backward pass with the walker's deceleration (stop at the end)."""
    with np.errstate(divide="ignore"):
        cap = np.sqrt(style.lateral_accel_mps2 / np.maximum(path.kappa, 1e-9))
    cap[-1] = 0.0
    ds = np.diff(path.s)
    for i in range(len(cap) - 2, -1, -1):
        cap[i] = min(cap[i], math.sqrt(cap[i + 1] ** 2 + 2.0 * style.decel_mps2 * ds[i]))
    return cap


def _integrate_leg(
    path: _Path, style: WalkerStyle, cruise_mps: float, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Time, arclength, speed and lateral offset along one leg at _DT_S (pure given the seed)."""
    rng = np.random.default_rng(seed)
    cap = _speed_cap(path, style)
    length = path.length_m
    dt = _DT_S
    a_ou = math.exp(-dt / 1.5)
    b_ou = math.sqrt(1.0 - a_ou**2)
    a_w = math.exp(-dt / _WANDER_TAU_S)
    b_w = math.sqrt(1.0 - a_w**2)
    phase = rng.uniform(0.0, 2.0 * math.pi)
    ou = ou_s = rng.standard_normal()
    wander = wander_s = rng.standard_normal()
    c_lp = dt / 0.5
    gain_v = math.sqrt((1.5 + 0.5) / 1.5)  # restores unit variance after the low-pass
    gain_w = math.sqrt((_WANDER_TAU_S + 0.5) / _WANDER_TAU_S)
    max_steps = int(200.0 / dt) + int(20.0 * length / max(cruise_mps, 0.05) / dt)
    chunk = 1024
    noise: list[list[float]] = []
    cap_l = cap.tolist()  # the path grid is uniform (_make_path): index it directly
    gain_l = path.offset_gain.tolist()
    n_last = len(cap_l) - 1
    inv_ds = n_last / length
    ts, ss, vs, lats = [0.0], [0.0], [0.0], [0.0]
    s = v = t = 0.0
    for k in range(max_steps):
        if k % chunk == 0:
            noise = rng.standard_normal((chunk, 2)).tolist()
        ramp_u = min(1.0, (t + dt) / style.ramp_up_s)
        ramp = ramp_u * ramp_u * (3.0 - 2.0 * ramp_u)
        ou = a_ou * ou + b_ou * noise[k % chunk][0]
        wander = a_w * wander + b_w * noise[k % chunk][1]
        # low-pass both (0.5 s) so that speed and lateral offset are smooth (an OU path is not)
        ou_s += c_lp * (ou - ou_s)
        wander_s += c_lp * (wander - wander_s)
        v_des = cruise_mps * max(0.0, 1.0 + style.speed_fluct_frac * gain_v * ou_s) * ramp
        j = min(int(s * inv_ds), n_last - 1)
        frac = s * inv_ds - j
        v_cap = cap_l[j] + (cap_l[j + 1] - cap_l[j]) * frac
        v_new = min(v_des, v_cap, v + style.accel_mps2 * dt)
        s_new = s + 0.5 * (v + v_new) * dt
        t += dt
        if s_new >= length - 1e-4:
            s_new, v_new = length, 0.0
        phase += 2.0 * math.pi * style.sway_freq_hz * dt * min(1.0, v_new / cruise_mps)
        s, v = s_new, v_new
        taper_u = min(1.0, min(s, length - s) / _TAPER_M)
        taper = taper_u * taper_u * (3.0 - 2.0 * taper_u)
        lat = (
            taper
            * gain_l[min(int(s * inv_ds), n_last)]
            * (style.sway_amp_m * math.sin(phase) + style.wander_sd_m * gain_w * wander_s)
        )
        ts.append(t)
        ss.append(s)
        vs.append(v)
        lats.append(lat)
        if s >= length:
            break
    else:  # pragma: no cover - guarded by max_steps sized from the path
        raise RuntimeError("walk integration did not reach the end of the leg")
    return np.array(ts), np.array(ss), np.array(vs), np.array(lats)


def _trip_speed(length_m: float, t: np.ndarray, s: np.ndarray) -> float:
    """Distance / time between leaving 0.1 m from the start and arriving within 0.1 m of the end.

    The same definition as :func:`walk_stats` applies to recorded walks (for a straight leg).
    """
    edge = min(0.1, 0.25 * length_m)
    t_leave = float(np.interp(edge, s, t))
    t_arrive = float(np.interp(length_m - edge, s, t))
    return (length_m - 2 * edge) / max(t_arrive - t_leave, 1e-9)


def _room_ahead_m(
    pts: np.ndarray, direction: np.ndarray, room: Room, margin_m: float
) -> np.ndarray:
    """How far from each point along its ``direction`` (unit) before the room shrunk by margin_m."""
    lo = np.array([room.x_min_m + margin_m, room.y_min_m + margin_m])
    hi = np.array([room.x_max_m - margin_m, room.y_max_m - margin_m])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(
            direction > 1e-12,
            (hi - pts) / direction,
            np.where(direction < -1e-12, (lo - pts) / direction, np.inf),
        )
    return np.maximum(0.0, t.min(axis=1))


def _soft_limit(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """x squeezed smoothly into (-lo, hi) (lo, hi >= 0): hi tanh(x / hi) above 0, alike below."""
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(hi > 0, hi * np.tanh(x / np.where(hi > 0, hi, 1.0)), 0.0)
        down = np.where(lo > 0, lo * np.tanh(x / np.where(lo > 0, lo, 1.0)), 0.0)
    return np.where(x >= 0, up, down)


def _leg(
    path: _Path, style: WalkerStyle, rng: np.random.Generator, room: Room | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One leg's (t, xy) at _DT_S, with the cruise speed solved for the walker's trip speed.

    With a ``room``, the lateral offset (sway and wander) is squeezed smoothly so that she keeps
    :data:`WALL_CLEARANCE_M` from the walls (people do not wander into a wall).
    """
    seed = int(rng.integers(2**63))
    target = style.trip_speed_mps
    cruise = 1.25 * target
    t, s, _v, lat = _integrate_leg(path, style, cruise, seed)
    avg = _trip_speed(path.length_m, t, s)
    tried = [(cruise, avg, t, s, lat)]
    prev: tuple[float, float] | None = None
    for _ in range(8):  # secant on cruise -> trip speed (increasing, near-proportional)
        if abs(avg - target) < 1e-3 or cruise >= 2.5:
            break
        if prev is None or abs(avg - prev[1]) < 1e-9:
            nxt = cruise * target / avg
        else:
            nxt = cruise + (target - avg) * (cruise - prev[0]) / (avg - prev[1])
        # At most a factor 2 per step: where the bends' speed cap binds all along the leg the
        # trip speed saturates, the secant's slope goes to 0 and its step is wild (it once sent
        # cruise to its 0.05 m/s floor and left a walker crawling 4 m in 75 s).
        nxt = min(2.0 * cruise, max(0.5 * cruise, nxt))
        prev = (cruise, avg)
        cruise = float(min(2.5, max(0.05, nxt)))
        t, s, _v, lat = _integrate_leg(path, style, cruise, seed)
        avg = _trip_speed(path.length_m, t, s)
        tried.append((cruise, avg, t, s, lat))
    if abs(avg - target) >= 1e-3:  # not converged: the trip speed saturates below the target
        # the closest trip speed; of those within 0.5 % of it, the lowest cruise (a saturated
        # leg gains nothing from a faster cruise but a sprint on its straight bits)
        err = min(abs(x[1] - target) for x in tried)
        ok = [x for x in tried if abs(x[1] - target) <= err + 0.005 * target]
        cruise, avg, t, s, lat = min(ok, key=lambda x: x[0])
    i = np.clip(np.searchsorted(path.s, s), 0, len(path.s) - 1)
    base = np.column_stack(
        [np.interp(s, path.s, path.pts[:, 0]), np.interp(s, path.s, path.pts[:, 1])]
    )
    nrm = path.normal[i]
    if room is not None:
        hi = _room_ahead_m(base, nrm, room, WALL_CLEARANCE_M)
        lo = _room_ahead_m(base, -nrm, room, WALL_CLEARANCE_M)
        lat = _soft_limit(lat, lo, hi)
    xy = base + nrm * lat[:, None]
    xy[-1] = path.pts[-1]
    return t, xy


def _dwell(
    xy_m: np.ndarray, dwell_s: float, rng: np.random.Generator, room: Room
) -> tuple[np.ndarray, np.ndarray]:
    """Standing at ``xy_m`` for ``dwell_s`` with ~2 mm postural sway (ending back on the point)."""
    n = max(1, int(round(dwell_s / _DT_S)))
    t = np.arange(1, n + 1) * _DT_S
    a = math.exp(-_DT_S / 1.0)
    e = np.zeros((n, 2))
    z = rng.standard_normal((n, 2)) * math.sqrt(1.0 - a * a)
    for k in range(1, n):
        e[k] = a * e[k - 1] + z[k]
    env = np.sin(np.pi * np.arange(1, n + 1) / (n + 1))[:, None]  # fades in and out
    xy = xy_m + 0.002 * e * env
    # a point on a wall (the paper's goal b is on x = -2.0): mirror the sway into the room
    lo = np.array([room.x_min_m, room.y_min_m])
    hi = np.array([room.x_max_m, room.y_max_m])
    xy = np.where(xy < lo, 2 * lo - xy, xy)
    xy = np.where(xy > hi, 2 * hi - xy, xy)
    return t, xy


def _assemble(
    pieces: list[tuple[np.ndarray, np.ndarray]],
    rate_hz: float,
    room: Room,
    person_id: str,
    source: str,
) -> Walk:
    """Concatenate (relative t, xy) pieces, sample at rate_hz, check the room."""
    ts, xys, t0 = [], [], 0.0
    for k, (t, xy) in enumerate(pieces):
        if k > 0 and t[0] == 0.0:
            t, xy = t[1:], xy[1:]
        ts.append(t + t0)
        xys.append(xy)
        t0 = ts[-1][-1] if len(ts[-1]) else t0
    t_all = np.concatenate(ts)
    xy_all = np.vstack(xys)
    n_out = int(math.floor(t_all[-1] * rate_hz + 1e-9)) + 1
    t_out = np.arange(n_out) / rate_hz
    if t_out[-1] < t_all[-1] - 1e-9:
        t_out = np.append(t_out, t_out[-1] + 1.0 / rate_hz)  # one more sample: at rest
    xy_out = np.column_stack(
        [np.interp(t_out, t_all, xy_all[:, 0]), np.interp(t_out, t_all, xy_all[:, 1])]
    )
    out = ~np.array([room.contains_xy(float(x), float(y)) for x, y in xy_out])
    if np.any(out):
        k = int(np.flatnonzero(out)[0])
        raise ValueError(
            f"{source}: the walk leaves the room at t = {t_out[k]:.2f} s, "
            f"({xy_out[k, 0]:.3f}, {xy_out[k, 1]:.3f}) m; move its points away from the walls"
        )
    return Walk(person_id=person_id, t_s=t_out, xy_m=xy_out, z_m=None, source=source)


def _point(p: Sequence[float], what: str, room: Room) -> np.ndarray:
    a = np.asarray(p, dtype=np.float64)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be two finite numbers (x, y) in metres, got {p!r}")
    if not room.contains_xy(float(a[0]), float(a[1])):
        raise ValueError(
            f"{what} ({a[0]:.3f}, {a[1]:.3f}) m is outside the room "
            f"x in [{room.x_min_m}, {room.x_max_m}], y in [{room.y_min_m}, {room.y_max_m}]"
        )
    return a


def _check_rate(rate_hz: float) -> None:
    if not (math.isfinite(rate_hz) and 0.5 <= rate_hz <= 1000.0):
        raise ValueError(f"rate_hz must be in [0.5, 1000], got {rate_hz}")


# ------------------------------------------------------------------------------------- generators


def straight(
    start_m: Sequence[float],
    goal_m: Sequence[float],
    *,
    seed: SeedLike,
    speed_mps: float | None = None,
    rate_hz: float = DEFAULT_RATE_HZ,
    room: Room = PAPER_ROOM,
    dwell_start_s: float = 0.0,
    dwell_goal_s: float | None = None,
    person_id: str = "h0",
) -> Walk:
    """A walker going straight from ``start_m`` to ``goal_m`` and stopping there.

    ``speed_mps`` fixes her trip speed (else drawn, see the module doc); ``dwell_goal_s`` is how
    long she stands at the goal afterwards (else her drawn ``dwell_s``).
    """
    _check_rate(rate_hz)
    rng = _rng(seed)
    a, b = _point(start_m, "start", room), _point(goal_m, "goal", room)
    style = draw_style(rng, speed_mps)
    pieces = []
    if dwell_start_s > 0:
        pieces.append(_dwell(a, dwell_start_s, rng, room))
    pieces.append(_leg(_make_path(np.array([a, b])), style, rng, room))
    g = style.dwell_s if dwell_goal_s is None else dwell_goal_s
    if g > 0:
        pieces.append(_dwell(b, g, rng, room))
    return _assemble(pieces, rate_hz, room, person_id, "walkgen:straight")


def _detour_points(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, r: float, dev_m: float, sign: float
) -> np.ndarray:
    """Centreline a -> b bulging ``dev_m`` to side ``sign`` around the obstacle's projection."""
    length = float(np.linalg.norm(b - a))
    u = (b - a) / length
    n = np.array([-u[1], u[0]])
    ac = float((c - a) @ u)
    plateau = 0.5 * r
    width = min(
        _DETOUR_WIDTH_PER_DEV * dev_m, max(0.3, ac - plateau), max(0.3, length - ac - plateau)
    )
    along = np.linspace(0.0, length, max(50, int(length / _DS_M)))
    x = (np.abs(along - ac) - plateau) / width
    bump = np.where(x <= 0, 1.0, np.where(x >= 1, 0.0, np.cos(0.5 * np.pi * np.clip(x, 0, 1)) ** 2))
    return a + np.outer(along, u) + np.outer(sign * dev_m * bump, n)


def detour(
    start_m: Sequence[float],
    goal_m: Sequence[float],
    obstacle_center_m: Sequence[float],
    obstacle_radius_m: float,
    *,
    seed: SeedLike,
    speed_mps: float | None = None,
    rate_hz: float = DEFAULT_RATE_HZ,
    room: Room = PAPER_ROOM,
    clearance_m: float = 0.3,
    deviation_m: float | None = None,
    side: str | None = None,
    dwell_goal_s: float | None = None,
    person_id: str = "h0",
) -> Walk:
    """The straight walk, detouring round a circular obstacle (centre, radius) on the floor.

    The path leaves the straight line by ``deviation_m`` (drawn from
    :data:`DETOUR_DEVIATION_RANGE_M` unless given; raised to what the obstacle needs: radius +
    ``clearance_m`` beyond the obstacle's centre), along a smooth cos^2 bump with a short plateau
    beside the obstacle.  ``side`` "left"/"right" (of the walking direction) or None: the side away
    from the obstacle's centre, or the other one if that would leave the room.  Raises
    ``ValueError`` if the obstacle does not block the straight line or no side fits in the room.
    """
    _check_rate(rate_hz)
    rng = _rng(seed)
    a, b = _point(start_m, "start", room), _point(goal_m, "goal", room)
    c = np.asarray(obstacle_center_m, dtype=np.float64)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise ValueError(f"obstacle centre must be two finite numbers, got {obstacle_center_m!r}")
    if not (obstacle_radius_m > 0 and math.isfinite(obstacle_radius_m)):
        raise ValueError(f"obstacle radius must be positive, got {obstacle_radius_m}")
    style = draw_style(rng, speed_mps)
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-u[1], u[0]])
    ac, off = float((c - a) @ u), float((c - a) @ n)
    need = obstacle_radius_m + clearance_m
    length = float(np.linalg.norm(b - a))
    if abs(off) >= need or ac <= 0 or ac >= length:
        raise ValueError(
            f"the obstacle at ({c[0]:.2f}, {c[1]:.2f}) m, radius {obstacle_radius_m} m, does not "
            "block the straight walk (no detour needed)"
        )
    if np.linalg.norm(c - a) < need or np.linalg.norm(c - b) < need:
        raise ValueError("the obstacle covers the start or the goal")
    lo, hi = DETOUR_DEVIATION_RANGE_M
    drawn = float(rng.uniform(lo, hi)) if deviation_m is None else float(deviation_m)
    if deviation_m is None:
        # no steeper than the bump's width = 1.5 x its deviation (46 deg at its steepest, as the
        # recorded coffee walkers leave their line): on a leg too short for the drawn deviation
        # she goes less far out (never less than the obstacle needs, below)
        along = min(ac, length - ac) - 0.5 * obstacle_radius_m
        drawn = min(drawn, max(0.3, along) / _DETOUR_WIDTH_PER_DEV)
    if side not in (None, "left", "right"):
        raise ValueError(f"side must be 'left', 'right' or None, got {side!r}")
    away = -1.0 if off > 0 else 1.0
    signs = [1.0 if side == "left" else -1.0] if side else [away, -away]
    errors = []
    for sign in signs:
        dev = max(drawn, need + sign * -off + 0.05)  # beyond the centre by radius + clearance
        pts = _detour_points(a, b, c, obstacle_radius_m, dev, sign)
        if np.min(np.linalg.norm(pts - c, axis=1)) < need - 1e-6:
            errors.append(f"side {sign:+.0f}: too close to the obstacle")
            continue
        # room for her sway beside the walls (wander is squeezed there); none near the ends
        margin = WALL_CLEARANCE_M + style.sway_amp_m
        along = np.linalg.norm(pts - a, axis=1)
        mid = (along > _TAPER_M) & (np.linalg.norm(pts - b, axis=1) > _TAPER_M)
        if not all(room.contains_xy(float(x), float(y), -margin) for x, y in pts[mid]) or not all(
            room.contains_xy(float(x), float(y)) for x, y in pts
        ):
            errors.append(f"{'left' if sign > 0 else 'right'}: leaves the room")
            continue
        pieces = [_leg(_make_path(pts), style, rng, room)]
        g = style.dwell_s if dwell_goal_s is None else dwell_goal_s
        if g > 0:
            pieces.append(_dwell(b, g, rng, room))
        return _assemble(pieces, rate_hz, room, person_id, "walkgen:detour")
    raise ValueError(f"no detour round the obstacle fits: {'; '.join(errors)}")


def triangle(
    start_m: Sequence[float],
    goal_a_m: Sequence[float],
    goal_b_m: Sequence[float],
    *,
    seed: SeedLike,
    speed_mps: float | None = None,
    rate_hz: float = DEFAULT_RATE_HZ,
    room: Room = PAPER_ROOM,
    pause_s: float | None = None,
    person_id: str = "h0",
) -> Walk:
    """Start -> goal a -> goal b -> back to the start, pausing at a and b and at the end.

    ``pause_s`` is the stand at each goal (else the walker's drawn ``dwell_s``, 0.5-1.5 s).
    """
    _check_rate(rate_hz)
    rng = _rng(seed)
    s = _point(start_m, "start", room)
    ga, gb = _point(goal_a_m, "goal a", room), _point(goal_b_m, "goal b", room)
    style = draw_style(rng, speed_mps)
    pause = style.dwell_s if pause_s is None else pause_s
    pieces = []
    for p, q in ((s, ga), (ga, gb), (gb, s)):
        pieces.append(_leg(_make_path(np.array([p, q])), style, rng, room))
        if pause > 0:
            pieces.append(_dwell(q, pause, rng, room))
    return _assemble(pieces, rate_hz, room, person_id, "walkgen:triangle")


def turn_away(
    start_m: Sequence[float],
    goal_m: Sequence[float],
    *,
    seed: SeedLike,
    turn_after_s: float = 4.0,
    turn: str = "back",
    away_m: float | None = None,
    speed_mps: float | None = None,
    rate_hz: float = DEFAULT_RATE_HZ,
    room: Room = PAPER_ROOM,
    person_id: str = "h0",
) -> Walk:
    """Walks straight towards ``goal_m``, then about ``turn_after_s`` later turns away from it.

    ``turn``: "back" (a tight U-turn, walking back towards the start: ``away_m`` defaults to the
    distance walked), "left" or "right" (a rounded 90-degree turn, then ``away_m``, default 1.5 m).
    She slows into the turn (curvature speed limit) without stopping, and stops at the end.  The
    turn point is where her speed profile puts her after ``turn_after_s`` (ramp-up included); it
    must lie short of the goal.
    """
    _check_rate(rate_hz)
    rng = _rng(seed)
    a, g = _point(start_m, "start", room), _point(goal_m, "goal", room)
    if turn not in ("back", "left", "right"):
        raise ValueError(f"turn must be 'back', 'left' or 'right', got {turn!r}")
    if not (turn_after_s > 0 and math.isfinite(turn_after_s)):
        raise ValueError(f"turn_after_s must be positive, got {turn_after_s}")
    style = draw_style(rng, speed_mps)
    u = (g - a) / np.linalg.norm(g - a)
    cruise = 1.25 * style.trip_speed_mps
    ramp = style.ramp_up_s  # distance of the smoothstep ramp-up: t^3/T^2 - t^4/(2 T^3), T/2 at T
    tr = min(turn_after_s, ramp)
    d_turn = cruise * (tr**3 / ramp**2 - tr**4 / (2 * ramp**3) + max(0.0, turn_after_s - ramp))
    if d_turn >= float(np.linalg.norm(g - a)) - 0.3:
        raise ValueError(
            f"turn_after_s = {turn_after_s} s: she would reach the goal first "
            f"({d_turn:.2f} m of {np.linalg.norm(g - a):.2f} m); turn earlier"
        )
    p = a + u * d_turn
    if turn == "back":
        q = p - u * (d_turn if away_m is None else float(away_m))
        pts = _fillet(a, p + u * 1e-3, q, 0.15)
    else:
        n = np.array([-u[1], u[0]]) * (1.0 if turn == "left" else -1.0)
        q = p + n * (1.5 if away_m is None else float(away_m))
        pts = _fillet(a, p, q, 0.35)
    _point(q, f"the end of the turn-away walk ({turn})", room)
    pieces = [_leg(_make_path(pts), style, rng, room), _dwell(q, style.dwell_s, rng, room)]
    return _assemble(pieces, rate_hz, room, person_id, f"walkgen:turn-away:{turn}")


# ------------------------------------------------------------------------------------ spec parser

KINDS = ("straight", "detour", "triangle", "turn-away")


def generate(
    spec: str,
    scenario: Scenario | None = None,
    *,
    seed: SeedLike,
    start_m: Sequence[float] | None = None,
    goal_m: Sequence[float] | None = None,
    goal_b_m: Sequence[float] | None = None,
    obstacle_center_m: Sequence[float] | None = None,
    obstacle_radius_m: float | None = None,
    room: Room | None = None,
    rate_hz: float = DEFAULT_RATE_HZ,
    person_id: str = "h0",
) -> Walk:
    """A walk from a short spec: ``KIND[:key=value,...]``, in a scenario's room or the paper's.

    KIND is ``straight``, ``detour`` (default obstacle: radius 0.25 m at the middle of the straight
    line), ``triangle`` (start -> goal -> goal_b -> start) or ``turn-away``.  Options:
    ``speed=<m/s>`` (all), ``dev=<m>`` and ``side=left|right`` (detour), ``pause=<s>`` (triangle),
    ``after=<s>``, ``turn=back|left|right`` and ``away=<m>`` (turn-away).  Examples:
    ``"straight"``, ``"detour:side=left,dev=1.0"``, ``"turn-away:turn=left,after=3"``.

    Geometry: an explicit keyword wins; else the ``scenario`` (a ``companion.scenario.Scenario``:
    its room, human start, first known goal as ``goal``, second as ``goal_b``, and its first
    unknown obstacle as the detour's obstacle: the circle through the rectangle's corners); else
    the paper's room, start (1.61, -1.02), goal (-0.17, 2.60) and goal b (-2.0, 0.78).
    """
    sc_room = sc_start = sc_goal = sc_goal_b = sc_centre = sc_radius = None
    if scenario is not None:
        sc_room = scenario.room
        sc_start = scenario.human_start_m
        sc_goal = scenario.goals_m[0] if scenario.goals_m else None
        sc_goal_b = scenario.goals_m[1] if len(scenario.goals_m) > 1 else None
        unknown = [ob for ob in scenario.obstacles if not ob.known]
        if unknown:
            ob = unknown[0]
            sc_centre = (0.5 * (ob.x_m[0] + ob.x_m[1]), 0.5 * (ob.y_m[0] + ob.y_m[1]))
            sc_radius = 0.5 * math.hypot(ob.x_m[1] - ob.x_m[0], ob.y_m[1] - ob.y_m[0])

    def pick(explicit: object, from_scenario: object, default: object) -> object:
        if explicit is not None:
            return explicit
        return default if from_scenario is None else from_scenario

    room = pick(room, sc_room, PAPER_ROOM)  # type: ignore[assignment]
    start_m = pick(start_m, sc_start, PAPER_START_M)  # type: ignore[assignment]
    goal_m = pick(goal_m, sc_goal, PAPER_GOAL_M)  # type: ignore[assignment]
    goal_b_m = pick(goal_b_m, sc_goal_b, PAPER_GOAL_B_M)  # type: ignore[assignment]
    obstacle_center_m = pick(obstacle_center_m, sc_centre, None)  # type: ignore[assignment]
    obstacle_radius_m = pick(obstacle_radius_m, sc_radius, 0.25)  # type: ignore[assignment]
    assert start_m is not None and goal_m is not None and goal_b_m is not None
    assert room is not None and obstacle_radius_m is not None
    kind, _, opts_text = spec.strip().partition(":")
    kind = kind.strip().lower().replace("_", "-")
    if kind == "turnaway":
        kind = "turn-away"
    if kind not in KINDS:
        raise ValueError(f"unknown walk generator {kind!r} in {spec!r} (known: {', '.join(KINDS)})")
    opts: dict[str, str] = {}
    for item in filter(None, (x.strip() for x in opts_text.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"walk spec {spec!r}: option {item!r} is not key=value")
        opts[key.strip().lower()] = value.strip()
    allowed = {
        "straight": {"speed"},
        "detour": {"speed", "dev", "side"},
        "triangle": {"speed", "pause"},
        "turn-away": {"speed", "after", "turn", "away"},
    }[kind]
    extra = sorted(set(opts) - allowed)
    if extra:
        raise ValueError(
            f"walk spec {spec!r}: unknown option(s) {', '.join(extra)} for {kind} "
            f"(allowed: {', '.join(sorted(allowed))})"
        )

    def num(key: str) -> float | None:
        if key not in opts:
            return None
        try:
            v = float(opts[key])
        except ValueError:
            raise ValueError(f"walk spec {spec!r}: {key}={opts[key]!r} is not a number") from None
        if not math.isfinite(v) or v <= 0:
            raise ValueError(f"walk spec {spec!r}: {key} must be a positive number")
        return v

    common = dict(
        seed=seed, speed_mps=num("speed"), rate_hz=rate_hz, room=room, person_id=person_id
    )
    if kind == "straight":
        return straight(start_m, goal_m, **common)  # type: ignore[arg-type]
    if kind == "detour":
        centre = (
            tuple(0.5 * (np.asarray(start_m) + np.asarray(goal_m)))
            if obstacle_center_m is None
            else obstacle_center_m
        )
        return detour(
            start_m,
            goal_m,
            centre,  # type: ignore[arg-type]
            obstacle_radius_m,
            deviation_m=num("dev"),
            side=opts.get("side"),
            **common,  # type: ignore[arg-type]
        )
    if kind == "triangle":
        return triangle(start_m, goal_m, goal_b_m, pause_s=num("pause"), **common)  # type: ignore[arg-type]
    after = num("after")
    return turn_away(
        start_m,
        goal_m,
        turn_after_s=4.0 if after is None else after,
        turn=opts.get("turn", "back"),
        away_m=num("away"),
        **common,  # type: ignore[arg-type]
    )


def walkers(kind: str, n: int, seed0: int = 0, **kw: object) -> list[Walk]:
    """``n`` walkers of one spec, reproducibly: walker i uses child i of ``SeedSequence(seed0)``.

    The i-th walker is the same whatever ``n`` is; person ids are ``w00``, ``w01``, ...
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    children = np.random.SeedSequence(seed0).spawn(n)
    return [
        generate(kind, seed=np.random.default_rng(ch), person_id=f"w{i:02d}", **kw)  # type: ignore[arg-type]
        for i, ch in enumerate(children)
    ]


# ------------------------------------------------------------------------ checks against recordings


def walk_stats(walk: Walk) -> dict[str, float]:
    """Gait statistics computed the same way for recorded and generated walks.

    Repeats are dropped first.  Speeds are displacements over a 0.4 s grid (the slowest dataset's
    rate) / 0.4 s; "moving" is speed > 0.1 m/s.  ``trip_speed_mps`` = path length / time between
    first leaving 0.1 m of the start and last arriving within 0.1 m of the end (path on a 0.4 s
    grid between those times).  ``straightness`` = chord / path length on the 0.4 s grid.
    ``max_lateral_m``: the largest distance from the start-end chord (nan for walks that end
    within 0.5 m of their start).  ``sway_rms_m``: RMS lateral offset from the walk's own 1 s
    moving average (on a 0.05 s grid, while moving at > 0.25 m/s), only when the walk was
    sampled at >= 8 Hz (else nan).
    """
    w = drop_repeats(walk)
    nan = float("nan")
    out = dict.fromkeys(
        (
            "median_mps",
            "q25_mps",
            "q75_mps",
            "trip_speed_mps",
            "straightness",
            "max_lateral_m",
            "sway_rms_m",
        ),
        nan,
    )
    if w.duration_s < 1.0 or len(w) < 3:
        return out
    t = np.arange(w.t_s[0], w.t_s[-1] + 1e-9, 0.4)
    x = np.column_stack([np.interp(t, w.t_s, w.xy_m[:, 0]), np.interp(t, w.t_s, w.xy_m[:, 1])])
    step = np.linalg.norm(np.diff(x, axis=0), axis=1)
    v = step / 0.4
    moving = v > 0.1
    if moving.sum() >= 2:
        out["median_mps"] = float(np.median(v[moving]))
        out["q25_mps"], out["q75_mps"] = (float(q) for q in np.percentile(v[moving], [25, 75]))
    path = float(step.sum())
    chord = x[-1] - x[0]
    if float(np.linalg.norm(chord)) > 0.5:
        u = chord / np.linalg.norm(chord)
        out["max_lateral_m"] = float(np.abs((w.xy_m - w.xy_m[0]) @ np.array([-u[1], u[0]])).max())
    if path > 0.5:
        out["straightness"] = float(np.linalg.norm(chord) / path)
        far0 = np.flatnonzero(np.linalg.norm(w.xy_m - w.xy_m[0], axis=1) > 0.1)
        far1 = np.flatnonzero(np.linalg.norm(w.xy_m - w.xy_m[-1], axis=1) > 0.1)
        if far0.size and far1.size and w.t_s[far1[-1]] > w.t_s[far0[0]]:
            t_leave, t_arrive = float(w.t_s[far0[0]]), float(w.t_s[far1[-1]])
            tt = np.linspace(t_leave, t_arrive, max(2, int((t_arrive - t_leave) / 0.4) + 1))
            xt = np.column_stack(
                [np.interp(tt, w.t_s, w.xy_m[:, 0]), np.interp(tt, w.t_s, w.xy_m[:, 1])]
            )
            trip = float(np.linalg.norm(np.diff(xt, axis=0), axis=1).sum())
            out["trip_speed_mps"] = trip / (t_arrive - t_leave)
    native_hz = (len(w) - 1) / w.duration_s
    if native_hz >= 8.0:
        dt = 0.05
        tt = np.arange(w.t_s[0], w.t_s[-1], dt)
        xx = np.column_stack(
            [np.interp(tt, w.t_s, w.xy_m[:, 0]), np.interp(tt, w.t_s, w.xy_m[:, 1])]
        )
        k = int(round(1.0 / dt)) | 1
        if len(tt) > 3 * k:
            ker = np.ones(k) / k
            sm = np.column_stack([np.convolve(xx[:, i], ker, mode="valid") for i in range(2)])
            raw = xx[k // 2 : len(tt) - k // 2]
            vel = np.gradient(sm, dt, axis=0)
            sp = np.linalg.norm(vel, axis=1)
            nrm = np.column_stack([-vel[:, 1], vel[:, 0]]) / np.maximum(sp, 1e-9)[:, None]
            lat = np.sum((raw - sm) * nrm, axis=1)
            m = sp > 0.25
            if m.sum() > 10:
                out["sway_rms_m"] = float(np.sqrt(np.mean(lat[m] ** 2)))
    return out


def _summarise(rows: list[dict[str, float]]) -> dict[str, float]:
    """Median over walks of each statistic (nan where no walk has it)."""
    out = {}
    for k in rows[0]:
        vals = np.array([r[k] for r in rows])
        vals = vals[~np.isnan(vals)]
        out[k] = float(np.median(vals)) if vals.size else float("nan")
    return out


def compare_with_recordings(data_dir: str | Path, n: int = 16, seed0: int = 0) -> str:
    """The markdown table of docs/walks.md: recorded walks vs generated walkers (medians)."""
    data = Path(data_dir)
    groups: list[tuple[str, int, dict[str, float]]] = []
    pilot = data / "pilot_walks_same_room"
    for name in ("sylvia_diagonal", "sylvia_right_angle", "sylvia_turn_around"):
        (w,) = load_walks(pilot / f"{name}.bag")
        groups.append((f"recorded {name}", 1, walk_stats(w)))
    for run in ("exp-1-run-2", "exp-3-run-2"):
        ws = [w for w in load_walks(data / "thor" / f"{run}.csv") if w.duration_s >= 4.0]
        groups.append(
            (
                f"recorded THÖR {run} ({len(ws)} pieces >= 4 s)",
                len(ws),
                _summarise([walk_stats(w) for w in ws]),
            )
        )
    for kind in KINDS:
        ws = walkers(kind, n, seed0)
        groups.append(
            (f"generated {kind} (n={n}, seed0={seed0})", n, _summarise([walk_stats(w) for w in ws]))
        )
    head = (
        "| walks | moving speed median (m/s) | IQR (m/s) | trip speed (m/s) | straightness | "
        "max lateral (m) | sway RMS (cm) |\n|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for label, _n, st in groups:
        lateral = "-" if math.isnan(st["max_lateral_m"]) else f"{st['max_lateral_m']:.2f}"
        sway = "n/a (2.5 Hz)" if math.isnan(st["sway_rms_m"]) else f"{100 * st['sway_rms_m']:.1f}"
        lines.append(
            f"| {label} | {st['median_mps']:.2f} | {st['q25_mps']:.2f}-{st['q75_mps']:.2f} | "
            f"{st['trip_speed_mps']:.2f} | {st['straightness']:.3f} | {lateral} | {sway} |"
        )
    return head + "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tools.walkgen [DATA_DIR]``: print the comparison table of docs/walks.md."""
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    data = Path(args[0]) if args else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    print(compare_with_recordings(data))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = [
    "DEFAULT_RATE_HZ",
    "KINDS",
    "PAPER_GOAL_B_M",
    "PAPER_GOAL_M",
    "PAPER_ROOM",
    "PAPER_START_M",
    "WalkerStyle",
    "compare_with_recordings",
    "detour",
    "draw_style",
    "generate",
    "straight",
    "triangle",
    "turn_away",
    "walk_stats",
    "walkers",
]
