"""The safe planner: time-indexed A* in the robot's planning space against an occupancy forecast.

Paper: Fisac, Bajcsy et al., RSS 2018, Sec. VI ("Safe Probabilistic Planning and Tracking").

Planning state x_R = (p_x, p_y, p_z) in the room frame (ENU, metres), moving up to ``speed_mps``
per axis.  The planner searches the time-expanded lattice (ix, iy, iz, k): a lattice of
``cell_m`` anchored at the start (the current *reference* state, never the measured one - the
tracking controller absorbs the difference), planner step k at time t_s + k*dt_s with
dt_s = cell_m / speed_mps, moves of -1/0/+1 cell per axis per step (26-neighbourhood + wait).

Cost (eq. opt_objective with c(x, u) = |u| + c0):  sum of move lengths (m) + c0 * elapsed time.

Safety (Proposition 1, eq. H_E): with FaSTrack's tracking-error box E (full widths
E_a = 2 * bound_m[a]) and the keep-out square of side l, the human states that could collide
with the robot at planning state x_R form the rectangle of side (l + E_x) x (l + E_y) centred on
(p_x, p_y).  Its forecast mass is the state's *marginal* collision probability.  A state is
rejected when the marginal exceeds ``p_th`` or when x_R + E leaves the room (z included).  Each
returned plan reports the largest marginal along it (eq. prob_approx, the paper's approximation
of P_coll) and their sum (a union bound, an upper bound of P_coll given the forecast).

Forecast time vs planner time: the forecast has its own step dt; at planner time tau the marginal
is the larger of the two bracketing forecast steps (``Occupancy.step_at``), which is exact at the
forecast's steps and conservative between them.

Time beyond the forecast horizon is never free: no state past the last forecast step is ever
created.  A plan that reaches the goal must be able to *hold* at the goal, with every marginal
<= p_th, from its arrival to the end of the forecast (``Plan.sample`` holds at the end, so the
hold is part of the plan).  If the forecast ends before the planner's own horizon, a plan may end
at the forecast's last step without reaching the goal (a "progress" plan, cost g + admissible
cost-to-go); the pipeline replans long before that step.  When no plan passes (the forecast
covers the planner's whole horizon and no safe path reaches the goal, or no safe path of any kind
exists, or the search budget runs out), the planner falls back: hold if holding at the start
passes to the horizon, otherwise a motion in the plane over ``fallback_horizon_s``: with
``fallback="minimax"`` (default) the one that minimises the largest marginal, ties broken by the
smaller sum (its first steps may go into risk when the bottleneck comes later); with
``fallback="escape"`` the one that keeps every marginal <= p_th for the longest time (time to
violation T = min{k : m_k > p_th}, maximised), ties broken by the smaller largest marginal and
then the smaller sum.

Known approximations (documented in docs/planner.md): safety is checked at the lattice states
(every dt_s), not in between; the paper's rectangle ignores z (people are tall); the marginal
approximation (eq. prob_approx) is optimistic - hence the sum is reported too.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from companion import planner_kernel as kern
from companion.errors import InputError
from companion.grid import Grid, Room
from companion.occupancy import Occupancy
from companion.roundabout import cost_to_go
from companion.scenario import Scenario

FloatArray = NDArray[np.float64]

FALLBACKS = ("escape", "minimax")  # PlannerSettings.fallback: the min-risk motion's objective


@dataclass(frozen=True)
class PlannerSettings:
    """Planner parameters (metres, seconds).  Use the presets; override with dataclasses.replace."""

    cell_m: float = 0.05  # lattice cell (<= 5 cm for the paper's claims)
    speed_mps: float = 0.25  # per-axis speed limit of the planning model
    p_th: float = 0.01  # reject a state whose marginal collision probability exceeds this
    keep_out_side_m: float = 0.3  # l: side of the keep-out square K around the person
    c0_m_per_s: float = 0.25  # time cost: one second costs as much as c0 metres of path
    horizon_s: float = 30.0  # planner horizon (the search stops at min(this, forecast end))
    max_expansions: int = 6_000  # search budget; exhausting it is a fallback, never a guess
    fallback_horizon_s: float = 3.0  # window of the min-risk fallback motion
    fallback: str = "minimax"  # min-risk motion: "minimax" | "escape" (docs/planner.md)
    free_z: bool = False  # False: z moves only stay or head to the goal altitude (see astar)
    count_off_grid_mass: bool = True  # add Occupancy.out_of_room when the rectangle leaves the grid
    # leaf-only searches score a progress leaf by the way round where she stands, not the
    # straight line through her (companion.roundabout); False: the straight line
    round_her: bool = True

    def __post_init__(self) -> None:
        for name in ("cell_m", "speed_mps", "horizon_s", "fallback_horizon_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise InputError(f"planner setting {name}: expected a finite number, got {v!r}")
            if v <= 0:
                raise InputError(f"planner setting {name} must be positive, got {v}")
        if self.fallback not in FALLBACKS:
            raise InputError(
                f"planner setting fallback must be one of {FALLBACKS}, got {self.fallback!r}"
            )
        if not 0.0 <= self.p_th < 1.0:
            raise InputError(f"planner setting p_th must be in [0, 1), got {self.p_th}")
        if not (math.isfinite(self.keep_out_side_m) and self.keep_out_side_m >= 0):
            raise InputError(
                f"planner setting keep_out_side_m must be >= 0, got {self.keep_out_side_m}"
            )
        if not (math.isfinite(self.c0_m_per_s) and self.c0_m_per_s > 0):
            raise InputError(f"planner setting c0_m_per_s must be > 0, got {self.c0_m_per_s}")
        if isinstance(self.max_expansions, bool) or not isinstance(self.max_expansions, int):
            raise InputError(
                f"planner setting max_expansions must be an int, got {self.max_expansions!r}"
            )
        if not 1 <= self.max_expansions <= 5_000_000:
            raise InputError(
                f"planner setting max_expansions must be in [1, 5e6], got {self.max_expansions}"
            )

    @property
    def dt_s(self) -> float:
        """Planner time step: one cell at full speed (0.2 s at 5 cm and 0.25 m/s)."""
        return self.cell_m / self.speed_mps

    @staticmethod
    def paper() -> PlannerSettings:
        """The paper's setting: 0.25 m/s per axis, P_th = 1 %, l = 0.3 m, on a 5 cm lattice."""
        return PlannerSettings()

    def for_scenario(self, scenario: Scenario) -> PlannerSettings:
        """These settings with the scenario's speed limit, keep-out side and P_th: the one
        derivation the daemon (``companion.daemon``) and the evaluation (``tools.evaluate``)
        share, so both fly the same planner."""
        return replace(
            self,
            speed_mps=scenario.robot_speed_mps,
            keep_out_side_m=scenario.keep_out_side_m,
            p_th=scenario.p_th,
        )

    @staticmethod
    def coarse(cell_m: float = 0.1) -> PlannerSettings:
        """A coarser lattice for quick studies and tests (same safety parameters)."""
        return PlannerSettings(cell_m=cell_m)


@dataclass(frozen=True)
class Plan:
    """A reference trajectory sampled every dt_s from the start (room frame, ENU).

    ``max_marginal`` / ``sum_marginal`` are over the planned future states (steps 1..) *and* the
    hold at the last point up to ``checked_until_s``; ``start_marginal`` is the start's (which no
    plan can change).  ``fallback`` is None for a regular plan, else why and what was done.
    """

    times_s: FloatArray  # (T,)
    positions_enu_m: FloatArray  # (T, 3)
    velocities_enu_mps: FloatArray  # (T, 3): velocity of the segment leaving each point (0 at end)
    max_marginal: float
    sum_marginal: float
    fallback: str | None
    expansions: int
    reached_goal: bool
    kind: str  # "goal", "progress", "hold" or "min-risk"
    start_marginal: float = 0.0
    checked_until_s: float = 0.0
    marginals: FloatArray = field(default_factory=lambda: np.zeros(0))  # per checked step 1..K

    def __post_init__(self) -> None:
        t = self.times_s
        p = self.positions_enu_m
        v = self.velocities_enu_mps
        if t.ndim != 1 or t.shape[0] < 1 or p.shape != (t.shape[0], 3) or v.shape != p.shape:
            raise ValueError("plan arrays must be times (T,), positions (T, 3), velocities (T, 3)")
        if t.shape[0] > 1 and not np.all(np.diff(t) > 0):
            raise ValueError("plan times must increase")
        for a in (t, p, v, self.marginals):
            a.setflags(write=False)

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1] - self.times_s[0])

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        """Reference (position_enu_m, velocity_enu_mps) at time t_s: piecewise linear, then hold."""
        if not math.isfinite(t_s):
            raise ValueError(f"sample time must be finite, got {t_s}")
        t = self.times_s
        if t_s < t[0] - 1e-9:
            raise ValueError(f"time {t_s:.3f} s is before the plan's start {t[0]:.3f} s")
        if t_s >= t[-1]:
            return self.positions_enu_m[-1].copy(), np.zeros(3)
        i = int(np.searchsorted(t, t_s, side="right")) - 1
        i = max(0, min(i, t.shape[0] - 2))
        frac = (t_s - t[i]) / (t[i + 1] - t[i])
        pos = self.positions_enu_m[i] + frac * (
            self.positions_enu_m[i + 1] - self.positions_enu_m[i]
        )
        return pos, self.velocities_enu_mps[i].copy()

    def setpoint(self, t_s: float, interval_s: float) -> tuple[FloatArray, FloatArray]:
        """What a vehicle is handed at t_s for the next ``interval_s`` (the setpoint period):
        (position_enu_m at t_s, mean velocity_enu_mps over [t_s, t_s + interval_s]).

        The vehicle moves its reference on at the setpoint's velocity until the next setpoint
        (``sitl.vehicle.SimVehicle`` and the SITL autopilot; PX4 takes it as feed-forward), so
        the velocity must be the one that takes it to the next setpoint's position, whatever the
        plan's knots.  ``sample``'s velocity is the segment's at t_s: at a knot just after t_s
        (a late plan's start ``now + latency`` can round an ulp past the control step it falls
        on) it is the segment before the knot, held for the whole period, and the next setpoint
        is |dv| * interval_s (5 mm at 0.25 m/s and 20 ms) away from where the vehicle put its
        reference: a jump outside the certificate's kinematic model.  The mean over the interval
        is a convex combination of the segments' velocities (Delta p / Delta t between knots), so
        it keeps their per-axis speed limit; with no knot inside the interval it is the
        segment's velocity (up to rounding)."""
        if not (math.isfinite(interval_s) and interval_s > 0):
            raise ValueError(f"setpoint interval must be finite and > 0, got {interval_s}")
        pos, _ = self.sample(t_s)
        nxt, _ = self.sample(t_s + interval_s)
        return pos, (nxt - pos) / interval_s


def _vec3(value: ArrayLike, what: str) -> FloatArray:
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected 3 numbers, got {value!r}") from None
    if a.shape != (3,):
        raise InputError(f"{what}: expected 3 numbers, got {value!r}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what}: expected finite numbers, got {a.tolist()}")
    return a


@dataclass(frozen=True)
class _Problem:
    """One planning query, reduced to arrays (shared by the kernel and the reference)."""

    occ: Occupancy
    settings: PlannerSettings
    t_s: float
    start: FloatArray
    goal: FloatArray
    half_x_m: float
    half_y_m: float
    n_steps: int  # K: planner steps 0..K
    allow_leaf: bool
    ka: NDArray[np.int64]
    kb: NDArray[np.int64]
    off: FloatArray  # per forecast step, mass added when the rectangle leaves the grid
    x_of: FloatArray
    y_of: FloatArray
    z_of: FloatArray
    sidx: tuple[int, int, int]
    xc0: NDArray[np.int64]
    xc1: NDArray[np.int64]
    xout: NDArray[np.bool_]
    yc0: NDArray[np.int64]
    yc1: NDArray[np.int64]
    yout: NDArray[np.bool_]
    xvalid: NDArray[np.bool_]
    yvalid: NDArray[np.bool_]
    zvalid: NDArray[np.bool_]
    goal_marginals: FloatArray  # (K+1,)
    k_goal: int  # first step from which holding at the goal passes to K (K+1: never)
    # leaf-only searches: the cost-to-go round where she stands (companion.roundabout), (ny, nx)
    # on the lattice; a (1, 1) array and use_round False otherwise
    round_cost: FloatArray = field(default_factory=lambda: np.zeros((1, 1)))
    use_round: bool = False

    def marginals(self, ks: NDArray[np.int64], pos: FloatArray) -> FloatArray:
        g = self.occ.grid
        return kern.marginals_at_points(
            self.occ.sat, self.occ.slack, self.off, self.ka, self.kb, ks.astype(np.int64),
            np.ascontiguousarray(pos[:, 0]), np.ascontiguousarray(pos[:, 1]),
            self.half_x_m, self.half_y_m, g.x0_m, g.y0_m, g.cell_m, g.nx, g.ny,
        )  # fmt: skip


def _axis_lattice(
    s: float, lo: float, hi: float, b: float, cell: float, axis: str, what: str
) -> tuple[FloatArray, int, NDArray[np.bool_]]:
    """Lattice positions s + i*cell whose E-box [p - b, p + b] lies in [lo, hi]; start index."""
    if s - b < lo - 1e-9 or s + b > hi + 1e-9:
        raise InputError(
            f"{what} {axis} = {s:.3f} m: its tracking-error box (+-{b:.3f} m) leaves the room "
            f"[{lo}, {hi}]"
        )
    i_min = math.ceil((lo + b - s) / cell - 1e-9)
    i_max = math.floor((hi - b - s) / cell + 1e-9)
    idx = np.arange(i_min, i_max + 1)
    pos = (s + idx * cell).astype(np.float64)
    valid = (pos - b >= lo - 1e-9) & (pos + b <= hi + 1e-9)
    return pos, -i_min, valid


def _col_ranges(
    pos: FloatArray, half: float, origin: float, gcell: float, n: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """Forecast-grid index ranges touched by [p - half, p + half] (as Occupancy.cell_range:
    clamped onto the grid, never empty)."""
    lo = np.floor((pos - half - origin) / gcell).astype(np.int64)
    hi = np.ceil((pos + half - origin) / gcell).astype(np.int64)
    out = (lo < 0) | (hi > n)
    lo = np.minimum(np.maximum(lo, 0), n - 1)
    return lo, np.maximum(np.minimum(hi, n), lo + 1), out


def _make_problem(
    occ: Occupancy,
    start_enu_m: ArrayLike,
    goal_enu_m: ArrayLike,
    t_s: float,
    bound_m: ArrayLike,
    room: Room,
    settings: PlannerSettings,
) -> _Problem:
    if not isinstance(occ, Occupancy):
        raise InputError(f"planner: expected an Occupancy forecast, got {type(occ).__name__}")
    if isinstance(t_s, bool) or not isinstance(t_s, int | float) or not math.isfinite(t_s):
        raise InputError(f"planner: time must be a finite number of seconds, got {t_s!r}")
    start = _vec3(start_enu_m, "planner start (reference state)")
    goal = _vec3(goal_enu_m, "planner goal")
    bound = _vec3(bound_m, "tracking-error bound_m")
    if np.any(bound < 0):
        raise InputError(f"tracking-error bound_m must be >= 0 (half-widths), got {bound.tolist()}")
    for what, p in (("start", start), ("goal", goal)):
        if not (
            room.contains_xy(float(p[0]), float(p[1])) and room.z_min_m <= p[2] <= room.z_max_m
        ):
            raise InputError(f"planner {what} {np.round(p, 3).tolist()} is outside the room")
    totals = occ.sat[:, -1, -1]
    if not (np.all(np.isfinite(totals)) and np.all(np.isfinite(occ.slack))):
        raise InputError("occupancy forecast contains NaN or infinite mass")
    if np.any(occ.slack < 0):
        raise InputError("occupancy forecast has negative slack")
    cell = settings.cell_m
    dt = settings.dt_s
    # planner steps inside the forecast
    end_s = occ.t0_s + occ.n_steps * occ.dt_s
    if t_s < occ.t0_s - occ.dt_s - 1e-9:
        raise InputError(
            f"planning time {t_s:.3f} s is more than one forecast step before the forecast's "
            f"start {occ.t0_s:.3f} s"
        )
    k_fc = math.floor((end_s - t_s) / dt + 1e-9)
    if k_fc < 1:
        raise InputError(
            f"the forecast ends at {end_s:.3f} s, less than one planner step ({dt:.3f} s) after "
            f"the planning time {t_s:.3f} s: no time past the forecast is treated as free"
        )
    k_pl = math.floor(settings.horizon_s / dt + 1e-9)
    n_steps = max(1, min(k_fc, k_pl))
    allow_leaf = k_fc < k_pl
    u = (t_s + np.arange(n_steps + 1) * dt - occ.t0_s) / occ.dt_s
    u = np.maximum(u, 0.0)  # before the forecast's step 0 (<= one step): step 0 stands for it
    ka = np.minimum(np.floor(u + 1e-9), occ.n_steps).astype(np.int64)
    kb = np.minimum(np.ceil(u - 1e-9), occ.n_steps).astype(np.int64)
    kb = np.maximum(kb, ka)
    if occ.out_of_room is not None and settings.count_off_grid_mass:
        off = np.asarray(occ.out_of_room, dtype=np.float64)
        if off.shape != occ.slack.shape or not np.all(np.isfinite(off)):
            raise InputError("occupancy out_of_room must be finite, one entry per step")
    else:
        off = np.zeros(occ.n_steps + 1)
    half_x = settings.keep_out_side_m / 2 + bound[0]
    half_y = settings.keep_out_side_m / 2 + bound[1]
    lat = []
    for a, (lo, hi) in enumerate(
        ((room.x_min_m, room.x_max_m), (room.y_min_m, room.y_max_m), (room.z_min_m, room.z_max_m))
    ):
        axis = "xyz"[a]
        _axis_lattice(float(goal[a]), lo, hi, float(bound[a]), cell, axis, "planner goal")
        lat.append(
            _axis_lattice(float(start[a]), lo, hi, float(bound[a]), cell, axis, "planner start")
        )
    g = occ.grid
    xc0, xc1, xout = _col_ranges(lat[0][0], half_x, g.x0_m, g.cell_m, g.nx)
    yc0, yc1, yout = _col_ranges(lat[1][0], half_y, g.y0_m, g.cell_m, g.ny)
    prob = _Problem(
        occ=occ, settings=settings, t_s=float(t_s), start=start, goal=goal,
        half_x_m=half_x, half_y_m=half_y, n_steps=n_steps, allow_leaf=allow_leaf,
        ka=ka, kb=kb, off=off,
        x_of=lat[0][0], y_of=lat[1][0], z_of=lat[2][0],
        sidx=(lat[0][1], lat[1][1], lat[2][1]),
        xc0=xc0, xc1=xc1, xout=xout, yc0=yc0, yc1=yc1, yout=yout,
        xvalid=lat[0][2], yvalid=lat[1][2], zvalid=lat[2][2],
        goal_marginals=np.zeros(0), k_goal=0,
    )  # fmt: skip
    ks = np.arange(n_steps + 1, dtype=np.int64)
    gm = prob.marginals(ks, np.repeat(goal[None, :], n_steps + 1, axis=0))
    bad = np.nonzero(gm > settings.p_th)[0]
    k_goal = int(bad[-1]) + 1 if bad.size else 0
    object.__setattr__(prob, "goal_marginals", gm)
    object.__setattr__(prob, "k_goal", k_goal)
    if settings.round_her and allow_leaf and _leaf_only(prob):
        object.__setattr__(prob, "round_cost", _round_cost(prob))
        object.__setattr__(prob, "use_round", True)
    return prob


def _leaf_only(prob: _Problem) -> bool:
    """No goal plan is possible inside the window: the goal cannot be held to its end, or it
    is more lattice steps away than the window has."""
    d = np.abs(prob.goal - prob.start)
    steps = math.ceil(float(d.max()) / prob.settings.cell_m - 1e-9)
    return prob.k_goal > prob.n_steps or steps > prob.n_steps


def _round_cost(prob: _Problem) -> FloatArray:
    """The leaves' cost-to-go round where she stands (``companion.roundabout``): the lattice
    cells above p_th at the window's last step, in the pieces that hold a cell she holds
    through the whole window (a stand and the spread round it, not a walker's way)."""
    st = prob.settings
    nx, ny = prob.x_of.size, prob.y_of.size
    pts = np.column_stack([np.tile(prob.x_of, ny), np.repeat(prob.y_of, nx), np.zeros(nx * ny)])
    ks = np.full(nx * ny, prob.n_steps, dtype=np.int64)
    last = (prob.marginals(ks, pts) > st.p_th).reshape(ny, nx)
    held = kern.held_through_window(
        prob.occ.sat, prob.occ.slack, prob.xc0, prob.xc1, prob.yc0, prob.yc1,
        int(prob.ka[1]), int(prob.kb[prob.n_steps]), st.p_th,
    )  # fmt: skip
    pieces, _ = ndimage.label(last, structure=np.ones((3, 3), dtype=bool))
    stood = np.unique(pieces[held & last])
    blocked = np.isin(pieces, stood[stood > 0])
    valid = prob.yvalid[:, None] & prob.xvalid[None, :]
    return cost_to_go(
        prob.x_of, prob.y_of, valid, blocked, prob.goal[:2], st.cell_m, st.c0_m_per_s * st.dt_s
    )


def _octile_delta(cell: float) -> float:
    """max over r in [-cell, cell]^3 of octile(r) - |r| (the free-form last move's slack)."""
    v = np.linspace(0.0, 1.0, 41)
    a, b, c = np.meshgrid(v, v, v, indexing="ij")
    s = -np.sort(-np.stack([a, b, c]), axis=0)
    octile = s[2] * math.sqrt(3) + (s[1] - s[2]) * math.sqrt(2) + (s[0] - s[1])
    gap = octile - np.sqrt(a * a + b * b + c * c)
    # the grid maximum plus the largest change of the gap within half a grid step in max-norm:
    # the gap's gradient has L1 norm <= 1 + 1 + 1 (octile) + sqrt(3) (Euclid) < 5
    return cell * (float(gap.max()) + 5.0 * 0.5 / 40)


@dataclass
class _Buffers:
    cap: int
    n_ix: NDArray[np.int32]
    n_iy: NDArray[np.int32]
    n_iz: NDArray[np.int32]
    n_k: NDArray[np.int32]
    n_parent: NDArray[np.int32]
    n_g: FloatArray
    n_closed: NDArray[np.bool_]
    n_isgoal: NDArray[np.bool_]
    hkey: NDArray[np.int64]
    hg: FloatArray
    hnode: NDArray[np.int32]
    tkeys: NDArray[np.int64]
    tvals: NDArray[np.int32]
    tstamp: NDArray[np.int32]
    stamp: int = 0

    @staticmethod
    def make(max_expansions: int) -> _Buffers:
        cap = 28 * max_expansions + 2  # each expansion adds at most 26 moves + wait + the goal
        hsize = 1 << max(10, (2 * cap).bit_length())
        z = _touched_zeros
        return _Buffers(
            cap=cap,
            n_ix=z(cap, np.int32), n_iy=z(cap, np.int32), n_iz=z(cap, np.int32),
            n_k=z(cap, np.int32), n_parent=z(cap, np.int32), n_g=z(cap, np.float64),
            n_closed=z(cap, np.bool_), n_isgoal=z(cap, np.bool_), hkey=z(cap, np.int64),
            hg=z(cap, np.float64), hnode=z(cap, np.int32),
            tkeys=z(hsize, np.int64), tvals=z(hsize, np.int32), tstamp=z(hsize, np.int32),
        )  # fmt: skip

    @property
    def nbytes(self) -> int:
        return sum(int(v.nbytes) for v in vars(self).values() if isinstance(v, np.ndarray))


def _touched_zeros(n: int, dtype: type[np.generic]) -> NDArray[Any]:
    """``n`` zeros, every page written now.  ``np.zeros`` maps pages that become resident only
    when first written: a search reaching further than any before then page-faults mid-replan
    and the process's memory steps up in flight (1.6 of these 16 MB were resident when made;
    tests/test_memory.py)."""
    out = np.empty(n, dtype)
    out.fill(0)
    return out


_STATUS_TEXT = {
    kern.EXHAUSTED: "no safe path to the goal within the horizon (search exhausted)",
    kern.BUDGET: "search budget exhausted before a safe path to the goal was found",
    kern.CAPACITY: "search node store full before a safe path to the goal was found",
}


class Planner:
    """The safe planner for one room and one tracking-error bound; reuses its work buffers
    (so one Planner per thread).

    ``bound_m`` are FaSTrack's tracking-error *half*-widths per axis (calibration artifact); the
    planner takes the full box width E = 2 * bound_m (conservative for a box centred on the plan).
    """

    def __init__(self, settings: PlannerSettings, room: Room, bound_m: ArrayLike) -> None:
        if not isinstance(settings, PlannerSettings):
            raise InputError(f"planner: expected PlannerSettings, got {type(settings).__name__}")
        if not isinstance(room, Room):
            raise InputError(f"planner: expected a Room, got {type(room).__name__}")
        self.settings = settings
        self.room = room
        self.bound_m = _vec3(bound_m, "tracking-error bound_m")
        if np.any(self.bound_m < 0):
            raise InputError(f"tracking-error bound_m must be >= 0, got {self.bound_m.tolist()}")
        self._delta_oct = _octile_delta(settings.cell_m)
        # work buffers, allocated (and touched) once so that no replan pays for page faults
        self._buf: _Buffers | None = _Buffers.make(settings.max_expansions)

    def problem(
        self, occ: Occupancy, start_enu_m: ArrayLike, goal_enu_m: ArrayLike, t_s: float
    ) -> _Problem:
        return _make_problem(
            occ, start_enu_m, goal_enu_m, t_s, self.bound_m, self.room, self.settings
        )

    def plan(
        self, occ: Occupancy, start_enu_m: ArrayLike, goal_enu_m: ArrayLike, t_s: float
    ) -> Plan:
        """Plan from the reference state ``start_enu_m`` at time ``t_s`` to ``goal_enu_m``."""
        prob = self.problem(occ, start_enu_m, goal_enu_m, t_s)
        if prob.k_goal > prob.n_steps and not prob.allow_leaf:
            return self._fallback(prob, self._goal_blocked_reason(prob), 0)
        status, path, expansions = self._search(prob)
        if path is None:
            return self._fallback(
                prob, self._search_failed_reason(prob, status, expansions), expansions
            )
        return self._finish(prob, path, status == kern.FOUND_GOAL, expansions, None)

    def plan_reference(
        self, occ: Occupancy, start_enu_m: ArrayLike, goal_enu_m: ArrayLike, t_s: float
    ) -> Plan:
        """Same as ``plan`` with the search and the min-risk fallback in pure Python (heapq,
        dicts, Occupancy.rect_mass).

        Slow: for tests on small problems, to check the numba kernel against.
        """
        prob = self.problem(occ, start_enu_m, goal_enu_m, t_s)
        if prob.k_goal > prob.n_steps and not prob.allow_leaf:
            return self._fallback(prob, self._goal_blocked_reason(prob), 0, reference=True)
        status, path, expansions = _reference_search(prob, self._delta_oct)
        if path is None:
            return self._fallback(
                prob, self._search_failed_reason(prob, status, expansions), expansions, True
            )
        return self._finish(prob, path, status == kern.FOUND_GOAL, expansions, None)

    # -- internals -------------------------------------------------------------------------

    def _search(self, prob: _Problem) -> tuple[int, FloatArray | None, int]:
        s = self.settings
        if self._buf is None:
            self._buf = _Buffers.make(s.max_expansions)
        b = self._buf
        b.stamp += 1
        if b.stamp >= 2**31 - 1:
            b.tstamp[:] = 0
            b.stamp = 1
        sx, sy, sz = prob.sidx
        status, term, expansions, _ = kern.astar(
            prob.occ.sat, prob.occ.slack, prob.off, prob.ka, prob.kb,
            prob.xc0, prob.xc1, prob.xout, prob.yc0, prob.yc1, prob.yout,
            prob.xvalid, prob.yvalid, prob.zvalid, prob.x_of, prob.y_of, prob.z_of,
            sx, sy, sz, float(prob.goal[0]), float(prob.goal[1]), float(prob.goal[2]),
            prob.n_steps, prob.k_goal, prob.allow_leaf, s.free_z, s.p_th, s.cell_m,
            s.c0_m_per_s * s.dt_s, self._delta_oct, s.max_expansions,
            prob.round_cost, prob.use_round,
            b.n_ix, b.n_iy, b.n_iz, b.n_k, b.n_parent, b.n_g, b.n_closed, b.n_isgoal,
            b.hkey, b.hg, b.hnode, b.tkeys, b.tvals, b.tstamp, b.stamp,
        )  # fmt: skip
        if term < 0:
            return int(status), None, int(expansions)
        chain = []
        node = int(term)
        parent = b.n_parent
        while node >= 0:
            chain.append(node)
            node = int(parent[node])
        ids = np.array(chain[::-1], dtype=np.int64)
        path = np.column_stack(
            [prob.x_of[b.n_ix[ids]], prob.y_of[b.n_iy[ids]], prob.z_of[b.n_iz[ids]]]
        )
        path[b.n_isgoal[ids]] = prob.goal  # the off-lattice goal node
        return int(status), path, int(expansions)

    def _search_failed_reason(self, prob: _Problem, status: int, expansions: int) -> str:
        text = _STATUS_TEXT[status] + f" ({expansions} expansions)"
        if prob.k_goal > prob.n_steps:
            text += "; and " + self._goal_blocked_reason(prob)
        return text

    def _goal_blocked_reason(self, prob: _Problem) -> str:
        k_bad = int(np.argmax(prob.goal_marginals[::-1] > prob.settings.p_th))
        k_last = prob.n_steps - k_bad
        return (
            f"the goal is not safe to hold to the end of the forecast: marginal "
            f"{prob.goal_marginals[k_last]:.3g} > p_th {prob.settings.p_th:g} at "
            f"{prob.t_s + k_last * prob.settings.dt_s:.2f} s (inside a person's keep-out)"
        )

    def _finish(
        self,
        prob: _Problem,
        path: FloatArray,
        reached: bool,
        expansions: int,
        fallback: str | None,
        kind: str | None = None,
    ) -> Plan:
        dt = prob.settings.dt_s
        n_pts = path.shape[0]
        times = prob.t_s + np.arange(n_pts, dtype=np.float64) * dt
        vel = np.zeros_like(path)
        vel[:-1] = np.diff(path, axis=0) / dt
        # checked steps 1..K: the path, then holding at its end
        ks = np.arange(prob.n_steps + 1, dtype=np.int64)
        pos = np.concatenate([path, np.repeat(path[-1:], max(0, prob.n_steps + 1 - n_pts), axis=0)])
        marg = prob.marginals(ks, pos[: prob.n_steps + 1])
        future = marg[1:]
        if kind is None:
            kind = "goal" if reached else "progress"
            # invariants of a regular plan, checked on the way out (not stripped by python -O)
            if future.size and float(future.max()) > prob.settings.p_th:
                raise AssertionError(
                    f"planner invariant: a planned state has marginal {future.max()}"
                )
            b = self.bound_m
            r = self.room
            lo = np.array([r.x_min_m, r.y_min_m, r.z_min_m]) + b - 1e-9
            hi = np.array([r.x_max_m, r.y_max_m, r.z_max_m]) - b + 1e-9
            if np.any(path[1:] < lo) or np.any(path[1:] > hi):
                raise AssertionError("planner invariant: a planned state's E-box leaves the room")
            if np.any(np.abs(vel) > prob.settings.speed_mps * (1 + 1e-6)):
                raise AssertionError("planner invariant: a planned move exceeds the speed limit")
        return Plan(
            times_s=times,
            positions_enu_m=path,
            velocities_enu_mps=vel,
            max_marginal=float(future.max()) if future.size else 0.0,
            sum_marginal=float(future.sum()),
            fallback=fallback,
            expansions=expansions,
            reached_goal=reached,
            kind=kind,
            start_marginal=float(marg[0]),
            checked_until_s=prob.t_s + prob.n_steps * dt,
            marginals=future.copy(),
        )

    def _fallback(
        self, prob: _Problem, reason: str, expansions: int, reference: bool = False
    ) -> Plan:
        s = prob.settings
        k_all = prob.n_steps
        ks = np.arange(1, k_all + 1, dtype=np.int64)
        hold = prob.marginals(ks, np.repeat(prob.start[None, :], k_all, axis=0))
        if hold.max() <= s.p_th:
            path = np.repeat(prob.start[None, :], k_all + 1, axis=0)
            return self._finish(
                prob, path, False, expansions, f"{reason}; holding (holding passes)", "hold"
            )
        k_fb = max(1, min(k_all, math.ceil(s.fallback_horizon_s / s.dt_s - 1e-9)))
        sx, sy, _ = prob.sidx
        escape = s.fallback == "escape"
        if reference:
            xs, ys = _reference_minimax(prob, k_fb, escape)
        elif escape:
            xs, ys, _, _, _ = kern.escape_xy(
                prob.occ.sat, prob.occ.slack, prob.off, prob.ka, prob.kb,
                prob.xc0, prob.xc1, prob.xout, prob.yc0, prob.yc1, prob.yout,
                prob.xvalid, prob.yvalid, sx, sy, k_fb, s.p_th,
            )  # fmt: skip
        else:
            xs, ys, _, _ = kern.minimax_xy(
                prob.occ.sat, prob.occ.slack, prob.off, prob.ka, prob.kb,
                prob.xc0, prob.xc1, prob.xout, prob.yc0, prob.yc1, prob.yout,
                prob.xvalid, prob.yvalid, sx, sy, k_fb,
            )  # fmt: skip
        path = np.column_stack([prob.x_of[xs], prob.y_of[ys], np.full(xs.shape[0], prob.start[2])])
        path[0] = prob.start
        plan = self._finish(prob, path, False, expansions, "", "min-risk")
        # invariants of the fallback motion: it starts at the start, one cell per axis per step
        step = np.abs(np.diff(path, axis=0))
        if np.any(step > s.cell_m * (1 + 1e-6)) or np.any(plan.positions_enu_m[0] != prob.start):
            raise AssertionError("planner invariant: the fallback motion leaves the lattice moves")
        if escape:
            t_viol = np.nonzero(plan.marginals[:k_fb] > s.p_th)[0]
            t_txt = f"{(t_viol[0] + 1) * s.dt_s:.2f} s" if t_viol.size else "none in the window"
            what = f"moving to keep every marginal <= p_th longest (first above at {t_txt}; "
        else:
            what = "moving to minimise the largest marginal ("
        msg = (
            f"{reason}; holding fails (largest marginal {hold.max():.3g} > p_th {s.p_th:g}): "
            f"{what}it is {plan.max_marginal:.3g})"
        )
        object.__setattr__(plan, "fallback", msg)
        return plan


def _reference_search(
    prob: _Problem, delta_oct: float, use_heuristic: bool = True
) -> tuple[int, FloatArray | None, int]:
    """Pure-Python twin of kern.astar (same rules, masses from Occupancy.rect_mass).

    States are (ix, iy, iz, k); a goal node is (-1, serial, 0, k).  ``use_heuristic=False`` is
    uniform-cost search (Dijkstra), to test the heuristic's admissibility against.
    """
    s = prob.settings
    occ = prob.occ
    cell = s.cell_m
    c0dt = s.c0_m_per_s * s.dt_s
    gx, gy, gz = (float(v) for v in prob.goal)
    nx, ny, nz = prob.x_of.size, prob.y_of.size, prob.z_of.size
    hx = prob.half_x_m
    hy = prob.half_y_m
    State = tuple[int, int, int, int]

    def marginal(ix: int, iy: int, k: int) -> float:
        x = float(prob.x_of[ix])
        y = float(prob.y_of[iy])
        out = 0.0
        for kf in {int(prob.ka[k]), int(prob.kb[k])}:
            m = occ.rect_mass(kf, x - hx, x + hx, y - hy, y + hy)
            if prob.xout[ix] or prob.yout[iy]:
                m += float(prob.off[kf])
            out = max(out, m)
        return out

    def heur(st: State) -> float:
        if not use_heuristic:
            return 0.0
        x, y, z = pos(st)
        d = sorted((abs(gx - x), abs(gy - y), abs(gz - z)), reverse=True)
        eu = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        oc = d[2] * math.sqrt(3) + (d[1] - d[2]) * math.sqrt(2) + (d[0] - d[1]) - delta_oct
        k_goal_h = prob.k_goal if prob.k_goal <= prob.n_steps else 0
        steps = max(math.ceil(d[0] / cell - 1e-9), k_goal_h - st[3])
        h = max(eu, oc) + c0dt * steps
        return max(h, float(prob.round_cost[st[1], st[0]])) if prob.use_round else h

    def pos(st: State) -> tuple[float, float, float]:
        return float(prob.x_of[st[0]]), float(prob.y_of[st[1]]), float(prob.z_of[st[2]])

    start: State = (prob.sidx[0], prob.sidx[1], prob.sidx[2], 0)
    best: dict[State, float] = {start: 0.0}
    parent: dict[State, State | None] = {start: None}
    closed: set[State] = set()
    rejected: set[State] = set()
    counter = 0
    heap: list[tuple[int, float, int, State]] = [
        (math.floor(heur(start) * 1e6 + 0.5), -0.0, counter, start)
    ]
    expansions = 0
    while heap:
        _, neg_g, _, st = heapq.heappop(heap)
        g = -neg_g
        if st in closed or g > best[st] + 1e-12:
            continue
        closed.add(st)
        if st[0] < 0:
            return kern.FOUND_GOAL, _ref_path(prob, parent, st), expansions
        ix, iy, iz, k = st
        x, y, z = pos(st)
        dxg, dyg, dzg = gx - x, gy - y, gz - z
        at_goal = abs(dxg) < 1e-9 and abs(dyg) < 1e-9 and abs(dzg) < 1e-9
        if at_goal and k >= prob.k_goal:
            return kern.FOUND_GOAL, _ref_path(prob, parent, st), expansions
        if k >= prob.n_steps:
            if prob.allow_leaf:
                return kern.FOUND_LEAF, _ref_path(prob, parent, st), expansions
            continue
        if expansions >= s.max_expansions:
            return kern.BUDGET, None, expansions
        expansions += 1
        k1 = k + 1
        if not at_goal and k1 >= prob.k_goal and max(abs(dxg), abs(dyg), abs(dzg)) <= cell + 1e-9:
            gg = g + math.sqrt(dxg * dxg + dyg * dyg + dzg * dzg) + c0dt
            counter += 1
            gst: State = (-1, counter, 0, k1)
            best[gst] = gg
            parent[gst] = st
            heapq.heappush(heap, (math.floor(gg * 1e6 + 0.5), -gg, counter, gst))
        zr: tuple[int, ...]
        if s.free_z:
            zr = (-1, 0, 1)
        elif dzg > 1e-9:
            zr = (0, 1)
        elif dzg < -1e-9:
            zr = (-1, 0)
        else:
            zr = (0,)
        for ddz in zr:
            jz = iz + ddz
            if not (0 <= jz < nz and prob.zvalid[jz]):
                continue
            for ddy in (-1, 0, 1):
                jy = iy + ddy
                if not (0 <= jy < ny and prob.yvalid[jy]):
                    continue
                for ddx in (-1, 0, 1):
                    jx = ix + ddx
                    if not (0 <= jx < nx and prob.xvalid[jx]):
                        continue
                    nst: State = (jx, jy, jz, k1)
                    if nst in rejected or nst in closed:
                        continue
                    nm = abs(ddx) + abs(ddy) + abs(ddz)
                    g1 = g + cell * (0.0, 1.0, math.sqrt(2), math.sqrt(3))[nm] + c0dt
                    if nst in best:
                        if g1 >= best[nst] - 1e-12:
                            continue
                    elif marginal(jx, jy, k1) > s.p_th:
                        rejected.add(nst)
                        continue
                    best[nst] = g1
                    parent[nst] = st
                    counter += 1
                    f = g1 + heur(nst)
                    heapq.heappush(heap, (math.floor(f * 1e6 + 0.5), -g1, counter, nst))
    return kern.EXHAUSTED, None, expansions


def _reference_minimax(
    prob: _Problem, n_steps: int, escape: bool = False
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Pure-Python twin of kern.minimax_xy, or of kern.escape_xy if ``escape`` (same recursion,
    same tie-breaking).  Values are compared as tuples: (largest, sum) for minimax,
    (-T, largest, sum) for escape (T: the first step whose marginal exceeds p_th, K + 1 if none).
    """
    occ = prob.occ
    hx, hy = prob.half_x_m, prob.half_y_m
    sx, sy, _ = prob.sidx
    nx, ny = prob.x_of.size, prob.y_of.size

    def marginal(jx: int, jy: int, k: int) -> float:
        x, y = float(prob.x_of[jx]), float(prob.y_of[jy])
        out = 0.0
        for kf in (int(prob.ka[k]), int(prob.kb[k])):
            m = occ.rect_mass(kf, x - hx, x + hx, y - hy, y + hy)
            if prob.xout[jx] or prob.yout[jy]:
                m += float(prob.off[kf])
            out = max(out, m)
        return out

    p_th = prob.settings.p_th
    alive = float(-(n_steps + 1))
    layer: dict[tuple[int, int], tuple[float, ...]] = {
        (sx, sy): (alive, 0.0, 0.0) if escape else (0.0, 0.0)
    }
    parents: list[dict[tuple[int, int], tuple[int, int]]] = [{}]
    order = (4, 0, 1, 2, 3, 5, 6, 7, 8)
    for k in range(1, n_steps + 1):
        new: dict[tuple[int, int], tuple[float, ...]] = {}
        par: dict[tuple[int, int], tuple[int, int]] = {}
        for jy in range(sy - k, sy + k + 1):
            if not (0 <= jy < ny and prob.yvalid[jy]):
                continue
            for jx in range(sx - k, sx + k + 1):
                if not (0 <= jx < nx and prob.xvalid[jx]):
                    continue
                best: tuple[float, ...] | None = None
                bp = (0, 0)
                for d in order:
                    p = (jx - (d % 3 - 1), jy - (d // 3 - 1))
                    if p not in layer:
                        continue
                    if best is None or layer[p] < best:
                        best, bp = layer[p], p
                if best is None:
                    continue
                m = marginal(jx, jy, k)
                if escape:
                    t_neg = float(-k) if (best[0] == alive and m > p_th) else best[0]
                    new[(jx, jy)] = (t_neg, max(best[1], m), best[2] + m)
                else:
                    new[(jx, jy)] = (max(best[0], m), best[1] + m)
                par[(jx, jy)] = bp
        layer = new
        parents.append(par)
    end = (sx, sy)
    for jy in range(sy - n_steps, sy + n_steps + 1):
        for jx in range(sx - n_steps, sx + n_steps + 1):
            if (jx, jy) in layer and layer[(jx, jy)] < layer[end]:
                end = (jx, jy)
    xs = np.empty(n_steps + 1, dtype=np.int64)
    ys = np.empty(n_steps + 1, dtype=np.int64)
    cur = end
    for k in range(n_steps, -1, -1):
        xs[k], ys[k] = cur
        if k > 0:
            cur = parents[k][cur]
    return xs, ys


def _ref_path(
    prob: _Problem,
    parent: dict[tuple[int, int, int, int], tuple[int, int, int, int] | None],
    st: tuple[int, int, int, int],
) -> FloatArray:
    pts = []
    node: tuple[int, int, int, int] | None = st
    while node is not None:
        if node[0] < 0:
            pts.append(prob.goal.copy())
        else:
            pts.append(np.array([prob.x_of[node[0]], prob.y_of[node[1]], prob.z_of[node[2]]]))
        node = parent[node]
    pts.reverse()
    return np.array(pts)


# -- benchmark (called by `wary bench`) ------------------------------------------------------------

PAPER_ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)
PAPER_ROBOT_START_ENU_M = (-0.27, 2.24, 1.5)
PAPER_ROBOT_GOAL_ENU_M = (-0.27, -0.80, 1.5)


def blob_occupancy(
    grid: Grid,
    t0_s: float,
    dt_s: float,
    centers_m: ArrayLike,
    sigma_m: ArrayLike,
    slack: ArrayLike | None = None,
) -> Occupancy:
    """A synthetic forecast: one isotropic Gaussian per step (mass 1 on the grid), for tests/bench.

    centers_m: (n_steps+1, 2) room-frame (x, y); sigma_m: scalar or (n_steps+1,) standard deviation.
    """
    c = np.asarray(centers_m, dtype=np.float64).reshape(-1, 2)
    sig = np.broadcast_to(np.asarray(sigma_m, dtype=np.float64), (c.shape[0],))
    xs, ys = grid.centers_m()
    d2 = (xs[None] - c[:, 0, None, None]) ** 2 + (ys[None] - c[:, 1, None, None]) ** 2
    occ = np.exp(-0.5 * d2 / sig[:, None, None] ** 2)
    total = occ.sum(axis=(1, 2), keepdims=True)
    if not np.all(total > 0):
        raise ValueError("blob_occupancy: a step's blob has no mass on the grid (centre too far)")
    occ /= total
    s = None if slack is None else np.asarray(slack, dtype=np.float64)
    return Occupancy.from_grids(grid, t0_s, dt_s, occ, s)
