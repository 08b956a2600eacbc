"""The places a flight learned, kept for the next one (issue 19, item 1).

A JSON file beside the scenario's config, written when the companion stops and read when it
starts, so that the next flight's beliefs start with the places people stood at before
(``companion.places``; ``Pipeline(places_m=...)``)::

    {"format": "wary-places", "version": 1, "room": [x_min, x_max, y_min, y_max],
     "places_m": [[x, y], ...]}

A missing file is no places.  A file that is not this (not JSON, another format or version,
another room, a place that is not a finite point inside the room, more than ``MAX_PLACES``) is
an ``InputError`` naming the file and what is wrong: a forged or stale file must not put goals
into her belief that the room does not have.  Writing replaces the file atomically (a temporary
file in the same directory, then a rename), so a crash mid-write leaves the old one.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import InputError
from companion.grid import Room

FORMAT = "wary-places"
VERSION = 1
MAX_PLACES = 64
MAX_BYTES = 64 * 1024


def _room_list(room: Room) -> list[float]:
    return [room.x_min_m, room.x_max_m, room.y_min_m, room.y_max_m]


def _check_places(raw: object, room: Room, where: str) -> NDArray[np.float64]:
    if not isinstance(raw, list) or len(raw) > MAX_PLACES:
        raise InputError(f"{where}: places_m must be a list of at most {MAX_PLACES} [x, y]")
    out = []
    for i, p in enumerate(raw):
        ok = (
            isinstance(p, list)
            and len(p) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in p)
        )
        if not ok or not all(math.isfinite(float(v)) for v in p):
            raise InputError(f"{where}: place {i} is not a finite [x, y] pair: {p!r}")
        if not room.contains_xy(float(p[0]), float(p[1])):
            raise InputError(f"{where}: place {i} {p!r} is outside the room")
        out.append([float(p[0]), float(p[1])])
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def load_places(path: str | Path, room: Room) -> NDArray[np.float64]:
    """The places (n, 2) in ``path`` for ``room``; none if the file does not exist."""
    p = Path(path)
    if not p.exists():
        return np.zeros((0, 2))
    if p.stat().st_size > MAX_BYTES:
        raise InputError(f"{p}: a places file is at most {MAX_BYTES} bytes")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{p}: not a places file ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"{p}: not a places file (format must be {FORMAT!r})")
    if data.get("version") != VERSION:
        raise InputError(f"{p}: places file version {data.get('version')!r}, this reads {VERSION}")
    if data.get("room") != _room_list(room):
        raise InputError(f"{p}: learned in another room {data.get('room')!r}, not this one")
    return _check_places(data.get("places_m"), room, str(p))


def save_places(path: str | Path, places_m: ArrayLike, room: Room) -> None:
    """Write the places (the last ``MAX_PLACES``), atomically."""
    p = Path(path)
    arr = np.asarray(places_m, dtype=np.float64).reshape(-1, 2)[-MAX_PLACES:]
    places = _check_places(arr.tolist(), room, f"{p} (writing)")
    text = json.dumps(
        {"format": FORMAT, "version": VERSION, "room": _room_list(room),
         "places_m": places.tolist()}
    )  # fmt: skip
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
