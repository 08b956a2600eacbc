"""The one place where the room frame (ENU, REP 103) and MAVLink's local frame (NED) meet.

ENU: x east, y north, z up.  NED: x north, y east, z down.  So (n, e, d) = (y, x, -z) and the
map is its own inverse.  Every conversion in the project goes through these two functions.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def _swap(v: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1] != 3:
        raise ValueError(f"expected a 3-vector (or ... x 3 array), got shape {a.shape}")
    out = np.empty_like(a)
    out[..., 0] = a[..., 1]
    out[..., 1] = a[..., 0]
    out[..., 2] = -a[..., 2]
    return out


def enu_to_ned(v_enu: ArrayLike) -> NDArray[np.float64]:
    """Room-frame (east, north, up) vector(s) -> MAVLink local (north, east, down)."""
    return _swap(v_enu)


def ned_to_enu(v_ned: ArrayLike) -> NDArray[np.float64]:
    """MAVLink local (north, east, down) vector(s) -> room-frame (east, north, up)."""
    return _swap(v_ned)
