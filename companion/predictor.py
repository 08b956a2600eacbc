"""The confidence-aware predictor: belief over (beta, goal), online speed, occupancy forecast.

A small stateful object over the pure functions of ``human_model``, ``belief`` and ``forecast``.
It never reads a clock: every call takes the time it is about.

Typical use, at the fixed rate ``settings.dt_s``::

    pred = Predictor(PredictorSettings.paper(), room, goals_m)
    pred.observe(t_s, xy_m)          # one belief update from the step since the last call
    occ = pred.forecast(t_s, xy_m)   # Occupancy for t_s .. t_s + horizon
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.belief import Belief
from companion.forecast import Stencils, build_stencils, forecast_occupancy
from companion.grid import Grid, Room
from companion.human_model import action_directions, heading_goal, observed_step_loglik
from companion.occupancy import Occupancy
from companion.places import StandWatch
from companion.settings import PredictorSettings

# Stencils depend only on (grid, room, goals, betas, step, headings): share them between predictors
# of one process (several people, or many evaluation flights), least recently used first out.
_SHARED_STENCILS: OrderedDict[tuple[object, ...], Stencils] = OrderedDict()
_SHARED_MAX = 16  # the cap is at least heading_quanta + 2: every heading set and the goals stay
# beyond that cap, sets are kept while they hold at most this many bytes, so that an evaluation
# cycling through methods (each its own betas, hence its own sets) does not rebuild them per flight
_SHARED_MAX_BYTES = 256 * 2**20
_SHARED_EVICTIONS = [0]  # bumped on each eviction: memos then forget (they must not keep alive
# what the shared cache let go, or each person holds her own copies)


class SpeedEstimator:
    """The person's walking speed, estimated online (the paper's "bootstrapped" parameter).

    Exponential average with time constant tau_s over steps faster than walking_min_mps (so that
    standing still does not drag the walking speed to zero):
        v <- v + (1 - exp(-dt/tau)) (|step| / dt - v).
    ``used_mps`` is the raw estimate held within [min_mps, max_mps]; ``clipped`` says when.

    Her cruise speed (the forecast's, ``PredictorSettings.speed_cruise_tau_s`` = tau_c): a peak
    of the estimate that decays towards it over the same walking steps,
        c <- max(v, c + (1 - exp(-dt/tau_c)) (v - c)),
    so a slow-down into a stop or a corner lowers it by a fraction dt/tau_c of the drop, not all
    of it; ``forecast_mps`` is max(v, c) held within [min_mps, max_mps] (v with tau_c = 0).
    """

    def __init__(self, s: PredictorSettings) -> None:
        self.raw_mps = s.speed_prior_mps
        self.cruise_mps = s.speed_prior_mps
        self._s = s

    def update(self, step_m: float, dt_s: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"speed update needs dt > 0, got {dt_s}")
        v = step_m / dt_s
        if v >= self._s.speed_walking_min_mps:
            alpha = 1.0 - math.exp(-dt_s / self._s.speed_tau_s)
            self.raw_mps += alpha * (v - self.raw_mps)
            tau_c = self._s.speed_cruise_tau_s
            if tau_c > 0:
                decay = 1.0 - math.exp(-dt_s / tau_c)
                peak = self.cruise_mps + decay * (self.raw_mps - self.cruise_mps)
                self.cruise_mps = max(peak, self.raw_mps)
            else:
                self.cruise_mps = self.raw_mps

    @property
    def used_mps(self) -> float:
        return min(max(self.raw_mps, self._s.speed_min_mps), self._s.speed_max_mps)

    @property
    def forecast_mps(self) -> float:
        """The speed the forecast walks at (before its margin): her cruise speed (class doc)."""
        v = max(self.raw_mps, self.cruise_mps)
        return min(max(v, self._s.speed_min_mps), self._s.speed_max_mps)

    @property
    def clipped(self) -> bool:
        return self.used_mps != self.raw_mps


@dataclass(frozen=True)
class UpdateReport:
    t_s: float
    measured: bool  # False when the step carried no information (a repeated sample)
    step_m: float
    speed_mps: float


class Predictor:
    def __init__(
        self,
        settings: PredictorSettings,
        room: Room,
        goals_m: ArrayLike,
        grid: Grid | None = None,
        max_cached_stencils: int = 10,
        places_m: ArrayLike = (),
    ) -> None:
        """``places_m``: places learned before (an earlier flight's, ``companion.places_file``):
        her belief starts with them, at most ``settings.places`` (the last ones), as if she had
        been seen standing at each."""
        self.settings = settings
        self.room = room
        self.goals_m = np.atleast_2d(np.asarray(goals_m, dtype=np.float64))
        if self.goals_m.shape[1] != 2 or not np.all(np.isfinite(self.goals_m)):
            raise ValueError(f"goals must be finite (x, y) pairs, got {self.goals_m.tolist()}")
        self.betas = np.asarray(settings.beta_values, dtype=np.float64)
        self.grid = grid if grid is not None else Grid.over_room(room, settings.cell_m)
        self.belief = Belief(settings.beta_values, self.fixed_goal_rows, settings.beta_prior)
        # the heading hypothesis: an exponential average of her unit steps (None: not walked yet)
        self._heading_vec: NDArray[np.float64] | None = None
        self._memo: dict[tuple[bytes, int], Stencils] = {}  # this predictor's stencil lookups
        self._memo_evictions = _SHARED_EVICTIONS[0]
        self.speed = SpeedEstimator(settings)
        self._dirs = action_directions(settings.n_headings)
        self._last_t_s: float | None = None
        self._last_xy_m: NDArray[np.float64] | None = None
        self._max_cached = max_cached_stencils
        self.updates = 0
        self.skipped_repeats = 0
        self.standing_steps = 0
        self.stencils_built = 0  # stencil sets this predictor had to build (not found shared)
        # places she stood at (companion.places): goal rows after the known goals and heading;
        # as arrays for the Bayes update and the stand watch (changed only when a place is made)
        self.places_m: list[NDArray[np.float64]] = []
        self._places_arr_m = np.zeros((0, 2))
        self._known_m = self.goals_m
        self._stand = (
            StandWatch(settings.place_dwell_s, settings.standing_goal_radius_m)
            if settings.places > 0
            else None
        )
        start = np.asarray(places_m, dtype=np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(start)):
            raise ValueError(f"places must be finite (x, y) pairs, got {start.tolist()}")
        for place in start[len(start) - min(len(start), settings.places) :]:
            self._add_place(place.copy())

    # -- belief -------------------------------------------------------------------------------
    def reset_track(self) -> None:
        """Forget the last position (after the person was lost); the belief is kept."""
        self._last_t_s = None
        self._last_xy_m = None
        if self._stand is not None:  # a stand does not span the time she was not seen
            self._stand.reset()

    def observe(
        self, t_s: float, xy_m: ArrayLike, update_speed: bool = True
    ) -> UpdateReport | None:
        """One update from the person's position at t_s: HMM time update, then Bayes.

        The first call only records the position.  A step of exactly zero length carries no
        information (a repeated mocap sample, not a person who stopped: real positions of a
        standing person still jitter), so only the time update runs.  ``update_speed=False``
        leaves the walking-speed estimate alone (the pipeline passes it while she moves faster
        than the model allows: a sprint is not evidence of her walking speed, and since standing
        never lowers the estimate, a sprint's speed would stay in every forecast after it).
        """
        xy = np.asarray(xy_m, dtype=np.float64).reshape(2)
        if not (math.isfinite(t_s) and np.all(np.isfinite(xy))):
            raise ValueError(f"observation must be finite, got t={t_s}, xy={xy.tolist()}")
        if self._last_t_s is None or self._last_xy_m is None:
            self._last_t_s, self._last_xy_m = t_s, xy
            return None
        dt = t_s - self._last_t_s
        if not dt > 0:
            raise ValueError(f"observation time must increase: {t_s} after {self._last_t_s}")
        step = xy - self._last_xy_m
        step_len = float(np.hypot(step[0], step[1]))
        periods = dt / self.settings.dt_s
        eps = 1.0 - (1.0 - self.settings.epsilon) ** periods
        self.belief.time_update(eps)
        walking = step_len / dt >= self.settings.speed_walking_min_mps
        measured = step_len > 0.0 and (
            walking or self.settings.standing_is_evidence or self._at_a_goal(xy)
        )
        self._watch_stand(t_s, xy, walking)
        if step_len > 0.0 and not measured:
            self.standing_steps += 1  # she stands: no evidence of her goal or confidence
        if measured:
            if update_speed:
                self.speed.update(step_len, dt)
            model_step_m = self.speed.used_mps * dt
            ll = observed_step_loglik(
                self._last_xy_m, step, self.goals_m, self.betas, model_step_m, self._dirs
            )
            if self.settings.heading_goal:
                # scored against the heading she had *before* this step (no peeking)
                h = self.heading_unit()
                if h is None:
                    ll_h = np.full((1, self.betas.size), -math.log(self._dirs.shape[0]))
                else:
                    g = heading_goal(self._last_xy_m, h)[None, :]
                    ll_h = observed_step_loglik(
                        self._last_xy_m, step, g, self.betas, model_step_m, self._dirs
                    )
                ll = np.vstack([ll, ll_h])
                self._update_heading(step, step_len, dt)
            if self.places_m:
                ll_p = observed_step_loglik(
                    self._last_xy_m, step, self._places_arr_m, self.betas, model_step_m,
                    self._dirs,
                )  # fmt: skip
                ll = np.vstack([ll, ll_p])
            self.belief.measurement_update(ll)
        elif step_len == 0.0:
            self.skipped_repeats += 1
        self._last_t_s, self._last_xy_m = t_s, xy
        self.updates += 1
        return UpdateReport(t_s, measured, step_len, self.speed.used_mps)

    def _watch_stand(self, t_s: float, xy_m: NDArray[np.float64], walking: bool) -> None:
        """A stand that ends here may make a place: it joins her belief (the oldest place is
        forgotten when ``places`` are already held)."""
        if self._stand is None:
            return
        place = self._stand.step(t_s, xy_m, walking, self._known_m)
        if place is not None:
            self._add_place(place)

    def _add_place(self, place: NDArray[np.float64]) -> None:
        if len(self.places_m) >= self.settings.places:
            self.belief.drop_goal(self.fixed_goal_rows)  # the oldest place's row
            self.places_m.pop(0)
        self.belief.add_goal(self.settings.place_prior)
        self.places_m.append(place)
        self._places_arr_m = np.array(self.places_m)
        self._known_m = np.vstack([self.goals_m, self._places_arr_m])

    @property
    def fixed_goal_rows(self) -> int:
        """The belief's goal rows that are always there: the known goals and, with
        ``heading_goal``, the heading hypothesis; the places' rows follow them."""
        return self.goals_m.shape[0] + (1 if self.settings.heading_goal else 0)

    def _heading_quantum(self) -> int:
        """Her heading's quantum (east before she has walked)."""
        h = self.heading_unit()
        return self._quantum(0.0 if h is None else math.atan2(h[1], h[0]))

    def _quantum(self, angle_rad: float) -> int:
        """The quantised heading (of ``heading_quanta``) nearest ``angle_rad``."""
        return round(angle_rad / (2.0 * math.pi / self.settings.heading_quanta))

    def _at_a_goal(self, xy_m: NDArray[np.float64]) -> bool:
        """Within ``standing_goal_radius_m`` of a known goal: standing there is having arrived,
        which the model explains (stay is then its best action by two step lengths)."""
        d_m = np.hypot(*(self.goals_m - xy_m).T)
        return bool(d_m.min() <= self.settings.standing_goal_radius_m)

    def heading_unit(self) -> NDArray[np.float64] | None:
        """Her recent walking direction (unit vector), or None before she has walked."""
        v = self._heading_vec
        if v is None:
            return None
        n = float(np.hypot(v[0], v[1]))
        return None if n < 1e-6 else v / n

    def _update_heading(self, step: NDArray[np.float64], step_len: float, dt_s: float) -> None:
        if step_len / dt_s < self.settings.speed_walking_min_mps:
            return  # standing: keep the last heading
        u = step / step_len
        if self._heading_vec is None:
            self._heading_vec = u.copy()
        else:
            alpha = 1.0 - math.exp(-dt_s / self.settings.heading_tau_s)
            self._heading_vec = self._heading_vec + alpha * (u - self._heading_vec)

    def coast(self, t_s: float) -> None:
        """An update period with no new measurement: only the HMM time update runs.

        The last observed position and time are kept, so the next ``observe`` scores the whole
        step since then.
        """
        if self._last_t_s is None:
            return
        if not t_s >= self._last_t_s:
            raise ValueError(f"coast time must not go back: {t_s} after {self._last_t_s}")
        self.belief.time_update(self.settings.epsilon)

    # -- forecast -----------------------------------------------------------------------------
    def forecast_clock(self) -> tuple[float, int, int, float]:
        """(forecast dt_s, number of steps, speed key, step length m) for the current speed.

        The forecast walks at ``forecast_speed_margin`` times her cruise speed (the estimate
        lags a person who speeds up; a forecast whose support ends short of her protects nothing
        there).  In ``forecast_step = "cell"`` mode (default) one forecast step is one cell:
        dt = cell / (margin * speed), so the stencils never depend on the speed and are built
        once; the horizon is covered by ceil(horizon / dt) steps.  In ``"dt"`` mode the step is
        ``dt_s`` and the step length margin * speed * dt_s is rounded up to ``speed_quantum``.
        """
        s = self.settings
        v = self.speed.forecast_mps * s.forecast_speed_margin
        if s.forecast_step == "cell":
            dt = self.grid.cell_m / v
            return dt, max(1, math.ceil(s.horizon_s / dt - 1e-9)), 0, self.grid.cell_m
        q = s.speed_quantum
        key = math.ceil(math.log(v * s.dt_s / self.grid.cell_m) / math.log1p(q) - 1e-9)
        return s.dt_s, s.n_steps, key, self.grid.cell_m * (1.0 + q) ** key

    def stencils(self) -> Stencils:
        """The known goals' stencils (per quantised speed in "dt" mode; one set in "cell" mode)."""
        return self._stencils_for(self.goals_m)

    def place_stencils(self, place_m: NDArray[np.float64], xy_m: NDArray[np.float64]) -> Stencils:
        """A place's stencils: the heading stencils of the quantised direction from her towards
        it (a far goal that way: she walks on past the place in the forecast, which only moves
        its mass further, never nearer, than the place's own policy would).  Within
        ``standing_goal_radius_m`` of it, where that direction means nothing, her heading's."""
        d = np.asarray(place_m, dtype=np.float64) - np.asarray(xy_m, dtype=np.float64)
        if float(np.hypot(d[0], d[1])) <= self.settings.standing_goal_radius_m:
            return self.heading_stencils()
        return self.heading_stencils(self._quantum(math.atan2(d[1], d[0])))

    def heading_stencils(self, quantum: int | None = None) -> Stencils:
        """The heading hypothesis' stencils: a far goal along her heading quantised to
        ``heading_quanta`` directions, from the room's centre (the policy is the same everywhere
        but at the walls).  ``quantum`` picks a quantised heading instead of hers."""
        n = self.settings.heading_quanta
        if quantum is None:
            quantum = self._heading_quantum()
        aq = 2.0 * math.pi * quantum / n
        centre = np.array(
            [
                0.5 * (self.room.x_min_m + self.room.x_max_m),
                0.5 * (self.room.y_min_m + self.room.y_max_m),
            ]
        )
        g = heading_goal(centre, np.array([math.cos(aq), math.sin(aq)]))
        return self._stencils_for(np.round(g[None, :], 6))

    def _heading_mixture(
        self, probs: NDArray[np.float64]
    ) -> tuple[list[Stencils], NDArray[np.float64]]:
        """The heading row's forecast as a binomial mixture over the 2s + 1 quanta round hers
        (``PredictorSettings.heading_spread_quanta``): their stencil sets, and the belief with
        that row split into weighted copies (the weights sum to 1: no mass made or lost)."""
        s = self.settings.heading_spread_quanta
        if s == 0:
            return [self.heading_stencils()], probs
        n = self.settings.heading_quanta
        q0 = self._heading_quantum()
        w = np.array([math.comb(2 * s, k) for k in range(2 * s + 1)], dtype=np.float64) / 4.0**s
        # wrapped into the quanta warm_stencils builds (-n/2 .. n/2)
        quanta = [((q0 + j + n // 2) % n) - n // 2 for j in range(-s, s + 1)]
        row = self.goals_m.shape[0]
        split = w[:, None] * probs[row][None, :]
        mixed = np.concatenate([probs[:row], split, probs[row + 1 :]])
        return [self.heading_stencils(q) for q in quanta], mixed

    def warm_stencils(self) -> int:
        """Build (or find shared) every stencil set a flight may ask for, before take-off: the
        known goals' set and, with ``heading_goal``, one per quantised heading, so that no set is
        built in flight whichever way she turns (each build of ``infer``'s sets takes 40-90 ms on
        the 2-core machine).  Returns how many had to be built.  In ``forecast_step = "dt"``
        mode the sets also depend on her quantised speed; only the current speed's are built."""
        before = self.stencils_built
        self.stencils()
        if self.settings.heading_goal or self.settings.places > 0:  # places use the same sets
            n = self.settings.heading_quanta
            # exactly the quanta heading_stencils() rounds her heading to (atan2 in [-pi, pi])
            for q in range(round(-n / 2), round(n / 2) + 1):
                self.heading_stencils(q)
        return self.stencils_built - before

    def _stencils_for(self, goals_m: NDArray[np.float64]) -> Stencils:
        _, _, q, step_m = self.forecast_clock()
        memo_key = (goals_m.tobytes(), q)
        if self._memo_evictions != _SHARED_EVICTIONS[0]:
            self._memo.clear()
            self._memo_evictions = _SHARED_EVICTIONS[0]
        memo = self._memo.get(memo_key)
        if memo is not None:
            return memo
        key = (
            self.grid,
            self.room,
            tuple(map(tuple, goals_m.tolist())),
            tuple(self.betas.tolist()),
            q,
            self.settings.speed_quantum,
            self.settings.n_headings,
        )
        st = _SHARED_STENCILS.get(key)
        if st is None:
            st = build_stencils(
                self.grid, self.room, goals_m, self.betas, step_m, self.settings.n_headings
            )
            _SHARED_STENCILS[key] = st
            self.stencils_built += 1
            cap = max(_SHARED_MAX, self._max_cached, self.settings.heading_quanta + 2)
            held = sum(v.gather.nbytes for v in _SHARED_STENCILS.values())
            while len(_SHARED_STENCILS) > cap and held > _SHARED_MAX_BYTES:
                _, gone = _SHARED_STENCILS.popitem(last=False)
                held -= gone.gather.nbytes
                _SHARED_EVICTIONS[0] += 1
        else:
            _SHARED_STENCILS.move_to_end(key)
        self._memo[memo_key] = st  # a subset of the shared cache: at most cap entries
        return st

    def forecast(
        self,
        t_s: float,
        xy_m: ArrayLike,
        use_kernel: bool = True,
        cov_m2: ArrayLike | None = None,
        clock: tuple[float, int] | None = None,
    ) -> Occupancy:
        """Occupancy for steps k = 0..n at t_s + k*dt (``forecast_clock``), starting from xy_m
        (optionally a Gaussian of covariance cov_m2 round it)."""
        s = self.settings
        dt_f, n_f, _, _ = self.forecast_clock()
        if clock is not None:
            # a shared clock (several people): in "cell" mode a shorter step than her own only
            # makes her faster in the forecast, which is conservative; a longer one is refused
            if s.forecast_step == "cell" and clock[0] > dt_f * (1 + 1e-9):
                raise ValueError(f"shared forecast step {clock[0]:.4f} s exceeds hers {dt_f:.4f} s")
            dt_f, n_f = clock
        groups = [self.stencils()]
        probs = self.belief.probs
        if s.heading_goal:
            heading_groups, probs = self._heading_mixture(probs)
            groups += heading_groups
        xy_now = np.asarray(xy_m, dtype=np.float64).reshape(2)
        groups += [self.place_stencils(p, xy_now) for p in self.places_m]
        return forecast_occupancy(
            self.grid,
            groups,
            probs,
            np.asarray(xy_m, dtype=np.float64).reshape(2),
            t_s,
            dt_f,
            n_f,
            s.drop_weight,
            s.trim_line_mass,
            use_kernel=use_kernel,
            cov_now_m2=None if cov_m2 is None else np.asarray(cov_m2, dtype=np.float64),
        )

    def summary(self) -> dict[str, object]:
        return {
            "beta_values": self.betas.tolist(),
            "beta_posterior": self.belief.beta_marginal().tolist(),
            "goal_posterior": self.belief.goal_marginal().tolist(),
            "mean_log_beta": self.belief.mean_log_beta(),
            "speed_mps": self.speed.used_mps,
            "speed_raw_mps": self.speed.raw_mps,
            "speed_forecast_mps": self.speed.forecast_mps,
            "places_m": [p.tolist() for p in self.places_m],
        }
