"""A constant-velocity Kalman filter for one person on the ground plane (filterpy).

State s = [x, vx, y, vy] (room frame ENU, metres and m/s), constant velocity between samples:
    x_{k+1} = x_k + dt vx_k, vx_{k+1} = vx_k + w (and likewise y), with the process noise of
    filterpy's Q_discrete_white_noise(var = ``accel_var_m2ps4``): the *discrete* white-noise
    acceleration model (piecewise constant over each interval), per axis
    Q = var [[dt^4/4, dt^3/2], [dt^3/2, dt^2]], so the process noise per second depends
    somewhat on the sample interval (``process_noise``, written out: filterpy builds it with
    scipy's block_diag, 0.8 ms a call, 13 % of a Monte-Carlo flight's CPU);
measurement z = [x, y] + v, v ~ N(0, meas_std_m^2 I).

Handling of what real mocap streams do:
- a repeated sample (bitwise the same position as the previous raw sample) carries no news and is
  ignored, so it is not read as the person stopping;
- an outlier is gated: a measurement whose innovation has a squared Mahalanobis distance above
  ``gate_chi2`` (chi^2 with 2 degrees of freedom) is rejected and counted.  If ``reinit_after``
  consecutive measurements are rejected the track restarts on them (the person really is there);
- a dropout (no measurement) lets the prediction run on: its covariance grows with time, so the
  forecast starts from a wider distribution;
- after ``lost_after_s`` without an accepted measurement the person is *lost*.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray


@dataclass(frozen=True)
class TrackerSettings:
    meas_std_m: float = 0.01
    # white-noise acceleration, (3 m/s^2)^2: people turn and stop that hard.  With 1 (m/s^2)^2
    # the chi^2 gate refused 1.2 % of the paper study's coffee samples (a person stepping round
    # the spill) where it should refuse 1e-4, the prediction ran on along her old heading and the
    # track restarted (docs/recorded.md); at 9 it refuses none of them (and 1 of THÖR's 4777)
    accel_var_m2ps4: float = 9.0
    init_speed_std_mps: float = 1.0
    gate_chi2: float = 18.4  # 2 dof, P(reject a good sample) = 1e-4
    reinit_after: int = 8
    lost_after_s: float = 1.0
    max_speed_mps: float = 3.0  # a person faster than this is not a person: reject

    def __post_init__(self) -> None:
        for name in ("meas_std_m", "accel_var_m2ps4", "init_speed_std_mps", "gate_chi2",
                     "lost_after_s", "max_speed_mps"):  # fmt: skip
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"tracker setting {name} must be positive, got {v}")


H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def _transition(dt_s: float) -> NDArray[np.float64]:
    f = np.eye(4)
    f[0, 1] = f[2, 3] = dt_s
    return f


def process_noise(dt_s: float, accel_var_m2ps4: float) -> NDArray[np.float64]:
    """Q (4 x 4, state [x, vx, y, vy]) of the discrete white-noise acceleration model over
    dt_s: filterpy's ``Q_discrete_white_noise(dim=2, dt=dt_s, var=accel_var_m2ps4,
    block_size=2, order_by_dim=True)`` bit for bit (tested; the same products in the same
    order), built without scipy."""
    a = 0.25 * dt_s**4 * accel_var_m2ps4
    b = 0.5 * dt_s**3 * accel_var_m2ps4
    c = dt_s**2 * accel_var_m2ps4
    q = np.zeros((4, 4))
    q[0, 0] = q[2, 2] = a
    q[0, 1] = q[1, 0] = q[2, 3] = q[3, 2] = b
    q[1, 1] = q[3, 3] = c
    return q


class PersonTracker:
    def __init__(self, settings: TrackerSettings | None = None) -> None:
        self.settings = settings or TrackerSettings()
        self.kf: KalmanFilter | None = None
        self.t_s: float | None = None  # time of the filter's state
        self.last_accept_s: float | None = None
        self._last_raw: tuple[float, float] | None = None
        self._rejects = 0
        self.counts = {"accepted": 0, "repeat": 0, "gated": 0, "too_fast": 0, "reinit": 0}

    def _init(self, t_s: float, xy: NDArray[np.float64]) -> None:
        s = self.settings
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([xy[0], 0.0, xy[1], 0.0])
        kf.P = np.diag([s.meas_std_m**2, s.init_speed_std_mps**2] * 2)
        kf.H = H.copy()
        kf.R = np.eye(2) * s.meas_std_m**2
        self.kf = kf
        self.t_s = t_s
        self.last_accept_s = t_s
        self._rejects = 0

    def _predict(self, t_s: float) -> None:
        assert self.kf is not None and self.t_s is not None
        dt = t_s - self.t_s
        if dt > 0:
            self.kf.predict(F=_transition(dt), Q=process_noise(dt, self.settings.accel_var_m2ps4))
            self.t_s = t_s

    @property
    def consecutive_rejects(self) -> int:
        """Measurements rejected in a row (``reinit_after`` of them restart the track)."""
        return self._rejects

    def lost(self, now_s: float) -> bool:
        return self.last_accept_s is None or now_s - self.last_accept_s > self.settings.lost_after_s

    def update(self, t_s: float, xy_m: NDArray[np.float64]) -> str:
        """Feed one measurement; returns what was done: accepted, repeat, gated, too_fast, reinit,
        or stale (older than the filter's state)."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(2)
        if not (math.isfinite(t_s) and np.all(np.isfinite(xy))):
            raise ValueError("tracker measurement must be finite")
        raw = (float(xy[0]), float(xy[1]))
        if self._last_raw == raw:
            self.counts["repeat"] += 1
            return "repeat"
        self._last_raw = raw
        if self.kf is None or self.lost(t_s):
            self._init(t_s, xy)
            self.counts["accepted"] += 1
            return "accepted"
        assert self.t_s is not None and self.last_accept_s is not None
        if t_s < self.t_s:
            return "stale"
        # a person cannot cover the distance from her last accepted position this fast
        dt_acc = max(t_s - self.last_accept_s, 1e-3)
        pos = np.array([self.kf.x[0], self.kf.x[2]])
        if np.hypot(*(xy - pos)) > self.settings.max_speed_mps * dt_acc + 0.1:
            return self._reject(t_s, xy, "too_fast")
        self._predict(t_s)
        y = xy - H @ self.kf.x
        s_mat = H @ self.kf.P @ H.T + self.kf.R
        d2 = float(y @ np.linalg.solve(s_mat, y))
        if d2 > self.settings.gate_chi2:
            return self._reject(t_s, xy, "gated")
        self.kf.update(xy)
        self.last_accept_s = t_s
        self._rejects = 0
        self.counts["accepted"] += 1
        return "accepted"

    def _reject(self, t_s: float, xy: NDArray[np.float64], why: str) -> str:
        self.counts[why] += 1
        self._rejects += 1
        if self._rejects >= self.settings.reinit_after:
            self._init(t_s, xy)
            self.counts["reinit"] += 1
            return "reinit"
        return why

    def estimate(self, t_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(position (2,), position covariance (2, 2)) predicted to t_s, without changing state."""
        if self.kf is None or self.t_s is None:
            raise ValueError("no person has been seen yet")
        dt = max(0.0, t_s - self.t_s)
        f = _transition(dt)
        q = process_noise(dt, self.settings.accel_var_m2ps4)
        x = f @ self.kf.x
        p = f @ self.kf.P @ f.T + q
        return np.array([x[0], x[2]]), p[np.ix_([0, 2], [0, 2])]

    def velocity(self) -> NDArray[np.float64]:
        if self.kf is None:
            return np.zeros(2)
        return np.array([self.kf.x[1], self.kf.x[3]])
