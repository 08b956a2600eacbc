"""A live view over the Foxglove WebSocket protocol (``foxglove-sdk``), for ``--foxglove``.

Channels: the flight log's JSON topics (``/poses``, ``/poses_dropped``, ``/belief``, ``/plan``,
``/setpoint``, ``/telemetry``; see :mod:`companion.flightlog`), plus two in Foxglove's own schemas
so the 3D panel draws them without configuration:

- ``/forecast`` (``foxglove.Grid``): the occupancy forecast as a grid of float32 cell masses in
  the ``room`` frame, row-major from the grid's (x0, y0) corner, rows along +y;
- ``/scene`` (``foxglove.SceneUpdate``): each person as a cylinder, the drone as a cube with its
  keep-out square.

The server binds 127.0.0.1 by default and uses its own foxglove ``Context``, so it does not mix
with other foxglove users in the process.  Open it in Foxglove with "Open connection" ->
``ws://127.0.0.1:PORT``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import foxglove
import numpy as np
from foxglove import messages as fm
from foxglove.channels import GridChannel, SceneUpdateChannel
from numpy.typing import ArrayLike

from companion.errors import InputError
from companion.flightlog import CHANNELS, _jsonable

FRAME_ID = "room"


def _stamp(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=int(t_ns // 1_000_000_000), nsec=int(t_ns % 1_000_000_000))


def _pose(x: float, y: float, z: float) -> fm.Pose:
    return fm.Pose(
        position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=0, y=0, z=0, w=1)
    )


def forecast_grid(
    mass_yx: ArrayLike, x0_m: float, y0_m: float, cell_m: float, t_ns: int
) -> fm.Grid:
    """An (ny, nx) array of cell masses ([iy, ix], as companion.grid) -> a foxglove Grid."""
    a = np.ascontiguousarray(np.asarray(mass_yx, dtype=np.float32))
    if a.ndim != 2 or a.size == 0:
        raise ValueError(f"forecast must be a non-empty (ny, nx) array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("forecast has non-finite cells")
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"cell size must be > 0, got {cell_m}")
    ny, nx = a.shape
    return fm.Grid(
        timestamp=_stamp(t_ns),
        frame_id=FRAME_ID,
        pose=_pose(x0_m, y0_m, 0.0),
        column_count=nx,
        cell_size=fm.Vector2(x=cell_m, y=cell_m),
        row_stride=nx * 4,
        cell_stride=4,
        fields=[
            fm.PackedElementField(
                name="mass", offset=0, type=fm.PackedElementFieldNumericType.Float32
            )
        ],
        data=a.tobytes(),
    )


def scene_update(
    people_m: Mapping[str, Sequence[float]],
    drone_m: Sequence[float] | None,
    keep_out_side_m: float,
    t_ns: int,
) -> fm.SceneUpdate:
    """People (id -> x, y[, z]) as 1.7 m cylinders; the drone as a cube with its keep-out box."""
    ts = _stamp(t_ns)
    entities = []
    for pid, p in people_m.items():
        entities.append(
            fm.SceneEntity(
                id=f"person/{pid}",
                frame_id=FRAME_ID,
                timestamp=ts,
                cylinders=[
                    fm.CylinderPrimitive(
                        pose=_pose(float(p[0]), float(p[1]), 0.85),
                        size=fm.Vector3(x=0.35, y=0.35, z=1.7),
                        bottom_scale=1.0,
                        top_scale=1.0,
                        color=fm.Color(r=0.9, g=0.3, b=0.2, a=0.8),
                    )
                ],
            )
        )
    if drone_m is not None:
        x, y, z = (float(v) for v in drone_m)
        entities.append(
            fm.SceneEntity(
                id="drone",
                frame_id=FRAME_ID,
                timestamp=ts,
                cubes=[
                    fm.CubePrimitive(
                        pose=_pose(x, y, z),
                        size=fm.Vector3(x=0.12, y=0.12, z=0.05),
                        color=fm.Color(r=0.1, g=0.4, b=0.9, a=1.0),
                    ),
                    fm.CubePrimitive(
                        pose=_pose(x, y, z),
                        size=fm.Vector3(x=keep_out_side_m, y=keep_out_side_m, z=0.02),
                        color=fm.Color(r=0.1, g=0.4, b=0.9, a=0.25),
                    ),
                ],
            )
        )
    return fm.SceneUpdate(entities=entities)


class FoxgloveView:
    """A Foxglove WebSocket server on ``host:port`` publishing wary's channels.

    ``port=0`` picks a free port (read it back from :attr:`port`).
    """

    def __init__(self, port: int = 8765, host: str = "127.0.0.1", name: str = "wary") -> None:
        if not 0 <= port < 65536:
            raise InputError(f"foxglove port must be 0-65535, got {port}")
        self.context = foxglove.Context()
        self._json: dict[str, foxglove.Channel] = {}
        for topic, schema_name in CHANNELS.items():
            self._json[topic] = foxglove.Channel(
                topic,
                schema={"title": schema_name, "type": "object"},
                message_encoding="json",
                context=self.context,
            )
        self._grid = GridChannel("/forecast", context=self.context)
        self._scene = SceneUpdateChannel("/scene", context=self.context)
        try:
            self.server = foxglove.start_server(
                name=name, host=host, port=port, context=self.context
            )
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
            raise InputError(f"cannot start the Foxglove server on {host}:{port}: {exc}") from None

    @property
    def port(self) -> int:
        return int(self.server.port)

    def log(self, topic: str, obj: Any, log_time_ns: int) -> None:
        """A JSON message on one of the flight log's topics."""
        ch = self._json.get(topic)
        if ch is None:
            raise InputError(f"no foxglove JSON channel {topic!r} (known: {sorted(self._json)})")
        ch.log(_jsonable(obj), log_time=int(log_time_ns))

    def log_forecast(
        self, mass_yx: ArrayLike, x0_m: float, y0_m: float, cell_m: float, t_ns: int
    ) -> fm.Grid:
        grid = forecast_grid(mass_yx, x0_m, y0_m, cell_m, t_ns)
        self._grid.log(grid, log_time=int(t_ns))
        return grid

    def log_scene(
        self,
        people_m: Mapping[str, Sequence[float]],
        drone_m: Sequence[float] | None,
        keep_out_side_m: float,
        t_ns: int,
    ) -> None:
        self._scene.log(scene_update(people_m, drone_m, keep_out_side_m, t_ns), log_time=int(t_ns))

    def has_subscribers(self, topic: str) -> bool:
        """Whether anything (a client subscription, a sink) listens on ``topic``."""
        if topic == "/forecast":
            return bool(self._grid.has_sinks())
        if topic == "/scene":
            return bool(self._scene.has_sinks())
        ch = self._json.get(topic)
        return bool(ch is not None and ch.has_sinks())

    def close(self) -> None:
        self.server.stop()
