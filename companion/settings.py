"""Settings of the confidence-aware predictor, as a frozen dataclass with named presets."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np


def log_spaced(lo: float, hi: float, n: int) -> tuple[float, ...]:
    """n values log-spaced from lo to hi inclusive."""
    if not (0 < lo < hi) or n < 2:
        raise ValueError(f"need 0 < lo < hi and n >= 2, got {lo}, {hi}, {n}")
    return tuple(float(b) for b in np.geomspace(lo, hi, n))


@dataclass(frozen=True)
class PredictorSettings:
    """Everything the human model, the belief and the forecast need.

    beta_values: the model-confidence hypotheses (paper: about 10, log-spaced 0.05 to 10).
    epsilon: fraction of belief mass the HMM time update moves towards uniform per update.
    dt_s: time between belief updates, and the forecast's time step (the same step length L
        defines Q's units in both, so beta means the same in the update and the forecast).
    horizon_s: how far ahead the forecast goes.
    cell_m: forecast grid cell side.
    n_headings: K, the number of walking headings (plus one "stay" action).
    speed_*: the walking speed the model uses is estimated online from the observed steps
        (exponential average with time constant speed_tau_s over steps faster than
        speed_walking_min_mps); the estimate is held within [speed_min_mps, speed_max_mps]
        and the raw value is reported beside it.
    speed_cruise_tau_s: the forecast walks at her cruise speed, the larger of that estimate and
        its peak, which decays towards it with this time constant over walking steps only (0: the
        forecast walks at the estimate, as in the paper).  She slows into every stop and corner and
        the estimate falls with her (a 0.6 m/s walker read 0.34 m/s standing at a corner); she sets
        off again at her cruise speed, and a forecast at the fallen estimate is 40 % short of her
        (docs/montecarlo.md, seed 64).  The belief's Q keeps the estimate: this is the forecast's.
    forecast_step: "cell" (one forecast step = one cell at the forecast speed, so stencils never
        depend on the speed) or "dt" (steps of dt_s; the bench's reference problem).
    forecast_speed_margin: the forecast walks at this multiple of the estimated speed (rounded up
        to ``speed_quantum``), because the estimate lags a person who speeds up.
    heading_goal: add one goal hypothesis "she keeps walking the way she is heading" (a goal
        at infinity along her recent heading, estimated online from her steps with time
        constant heading_tau_s and quantised to heading_quanta directions for the forecast).
        Our extension of the paper's goal set (its Sec. IV-C "online model updates"): a person
        walking straight to a goal the robot does not know is then explained, and forecast,
        instead of being read as a random walk round where she stands.
    heading_spread_quanta: s, the heading hypothesis' forecast walks a binomial mixture of the
        2s + 1 quantised headings round hers (weights C(2s, k) / 4^s, a standard deviation of
        sqrt(s / 2) quanta: 8 degrees at s = 1 of 32 quanta); 0: her one quantum.  Her heading
        2 s later differs from the estimate by a median 4-18 degrees on recorded walks (p90
        11-55 degrees: ETH/UCY, THOR, the paper's study, the pilot walks; docs/predict.md, "her
        cruise speed and a spread of headings"), while the confident heading lobe, a fresh draw
        of the step's heading every step, spreads her 0.09 m (std) sideways in 2 s, against the
        recorded 0.07-0.27 m median offset.  The belief keeps one row.
    standing_is_evidence: whether a step slower than ``speed_walking_min_mps`` (she stands; what
        moves is sensor jitter and the filter's drift) is scored by the Bayes update.  The paper's
        Q ties "stay" with the best heading, so scoring a standing person drives the belief to
        the highest beta within a second: the forecast of someone who has not yet chosen where
        to go becomes its sharpest.  False (ours): only the HMM time update runs while she
        stands, so her belief relaxes towards uniform; True: the paper's update of every step.
        Standing within ``standing_goal_radius_m`` of a known goal is scored either way: there
        "stay" is the model's best action by two step lengths (she has arrived), and a belief
        left to relax would send her, in the forecast, on to every other goal for as long as she
        stands there (the drone waited 0.3 m short of its goal in the pilot walk
        sylvia_right_angle while she stood at hers).
    places: how many places she stood at (``companion.places``) her belief keeps as goal
        hypotheses, the oldest forgotten first (0: none, the paper's goal set and the heading
        goal only).  A place is a stand of at least ``place_dwell_s`` farther than
        ``standing_goal_radius_m`` from every known goal; it joins her belief with
        ``place_prior`` of its mass when she walks off.
    drop_weight: total belief weight of (beta, goal) components the forecast may skip for speed;
        the skipped weight is carried as slack, so rectangle masses stay upper bounds.
    trim_line_mass: an edge row/column of a component's window whose mass is below this is
        pruned (its mass also carried as slack).
    """

    beta_values: tuple[float, ...] = field(default_factory=lambda: log_spaced(0.05, 10.0, 10))
    beta_prior: tuple[float, ...] | None = None
    epsilon: float = 0.01
    dt_s: float = 0.1
    horizon_s: float = 4.0
    cell_m: float = 0.05
    n_headings: int = 16
    speed_prior_mps: float = 0.47
    speed_min_mps: float = 0.2
    speed_max_mps: float = 2.0
    speed_tau_s: float = 1.0
    speed_walking_min_mps: float = 0.15
    speed_cruise_tau_s: float = 10.0
    drop_weight: float = 1e-3
    trim_line_mass: float = 1e-7
    speed_quantum: float = 0.1
    forecast_step: str = "cell"
    forecast_speed_margin: float = 1.1
    heading_goal: bool = True
    heading_tau_s: float = 0.7
    heading_quanta: int = 32
    heading_spread_quanta: int = 1
    standing_is_evidence: bool = False
    standing_goal_radius_m: float = 0.5
    places: int = 2
    place_dwell_s: float = 1.0
    place_prior: float = 0.1

    def __post_init__(self) -> None:
        b = self.beta_values
        if len(b) < 1 or any(not (math.isfinite(x) and x > 0) for x in b):
            raise ValueError(f"beta_values must be positive and finite, got {b}")
        if self.beta_prior is not None:
            p = self.beta_prior
            if len(p) != len(b) or any(not (x >= 0) for x in p) or sum(p) <= 0:
                raise ValueError("beta_prior must have one non-negative weight per beta")
        if not 0.0 <= self.epsilon < 1.0:
            raise ValueError(f"epsilon must be in [0, 1), got {self.epsilon}")
        for name in (
            "dt_s",
            "horizon_s",
            "cell_m",
            "speed_prior_mps",
            "speed_tau_s",
            "heading_tau_s",
            "standing_goal_radius_m",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        if not (math.isfinite(self.speed_cruise_tau_s) and self.speed_cruise_tau_s >= 0):
            raise ValueError(f"speed_cruise_tau_s must be >= 0, got {self.speed_cruise_tau_s}")
        if not 0 < self.speed_min_mps <= self.speed_prior_mps <= self.speed_max_mps:
            raise ValueError("need 0 < speed_min_mps <= speed_prior_mps <= speed_max_mps")
        if isinstance(self.places, bool) or not (isinstance(self.places, int) and self.places >= 0):
            raise ValueError(f"places must be an integer >= 0, got {self.places!r}")
        if not (math.isfinite(self.place_dwell_s) and self.place_dwell_s > 0):
            raise ValueError(f"place_dwell_s must be positive, got {self.place_dwell_s}")
        if not 0.0 < self.place_prior < 1.0:
            raise ValueError(f"place_prior must be in (0, 1), got {self.place_prior}")
        hs = self.heading_spread_quanta
        if isinstance(hs, bool) or not (isinstance(hs, int) and 0 <= 2 * hs < self.heading_quanta):
            raise ValueError(
                f"heading_spread_quanta must be an integer in [0, heading_quanta/2), got {hs!r}"
            )
        if self.n_headings < 4:
            raise ValueError(f"n_headings must be at least 4, got {self.n_headings}")
        if self.forecast_step not in ("cell", "dt"):
            raise ValueError(f"forecast_step must be 'cell' or 'dt', got {self.forecast_step!r}")
        if not (math.isfinite(self.forecast_speed_margin) and self.forecast_speed_margin >= 1):
            raise ValueError("forecast_speed_margin must be at least 1")
        if not 0 <= self.drop_weight < 0.5:
            raise ValueError(f"drop_weight must be in [0, 0.5), got {self.drop_weight}")

    @property
    def n_steps(self) -> int:
        return max(1, round(self.horizon_s / self.dt_s))

    def with_(self, **kw: object) -> PredictorSettings:
        return replace(self, **kw)  # type: ignore[arg-type]

    @staticmethod
    def paper() -> PredictorSettings:
        """The paper's setting on a 5 cm grid: 10 betas in [0.05, 10], 4 s ahead."""
        return PredictorSettings()

    @staticmethod
    def cautious() -> PredictorSettings:
        """The predictor of ``PipelineSettings.cautious()`` (docs/montecarlo.md): the paper preset
        with the forecast walking at twice her estimated speed and a 0.2 s heading time constant,
        so that the forecast is not a second late after a stand, a turn or a detour."""
        return PredictorSettings(forecast_speed_margin=2.0, heading_tau_s=0.2)

    @staticmethod
    def reference() -> PredictorSettings:
        """Bench problem (a): the authors' implementation's size: 10 steps of 0.21 s, 5 betas."""
        return PredictorSettings(
            beta_values=log_spaced(0.05, 10.0, 5),
            dt_s=0.21,
            horizon_s=2.1,
            cell_m=0.146,
            forecast_step="dt",
            forecast_speed_margin=1.0,
            speed_cruise_tau_s=0.0,
        )

    @staticmethod
    def fine() -> PredictorSettings:
        """Bench problem (b): 5 cm cells, 4 s horizon, 10 betas (x the scenario's goals)."""
        return PredictorSettings(cell_m=0.05, horizon_s=4.0, dt_s=0.1)
