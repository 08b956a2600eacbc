"""The Foxglove live view: a real WebSocket client subscribes and receives forecast/belief data."""

from __future__ import annotations

import asyncio
import json
import struct
import time

import numpy as np
import pytest
import websockets

from companion.foxglove_view import FoxgloveView, forecast_grid

# foxglove-sdk 0.30 speaks the Foxglove WebSocket protocol under the subprotocol name
# "foxglove.sdk.v1" and refuses a handshake offering only the older "foxglove.websocket.v1".
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


async def _subscribe_and_receive(view: FoxgloveView, topic: str, publish) -> tuple[dict, bytes]:
    url = f"ws://127.0.0.1:{view.port}"
    async with websockets.connect(url, subprotocols=SUBPROTOCOLS) as ws:  # type: ignore[arg-type]
        channels: dict[str, dict] = {}
        while topic not in channels:
            msg = await asyncio.wait_for(ws.recv(), 5.0)
            if isinstance(msg, str):
                d = json.loads(msg)
                if d["op"] == "advertise":
                    channels.update({c["topic"]: c for c in d["channels"]})
        ch = channels[topic]
        await ws.send(
            json.dumps({"op": "subscribe", "subscriptions": [{"id": 42, "channelId": ch["id"]}]})
        )
        # the subscription is processed asynchronously: publish until a message arrives
        for _ in range(100):
            publish()
            try:
                msg = await asyncio.wait_for(ws.recv(), 0.05)
            except TimeoutError:
                continue
            if isinstance(msg, bytes) and msg[0] == 0x01:  # MessageData
                sub_id, _log_time_ns = struct.unpack_from("<IQ", msg, 1)
                assert sub_id == 42
                return ch, msg[13:]
        raise AssertionError(f"no message on {topic}")


@pytest.fixture
def view():
    v = FoxgloveView(port=0)
    yield v
    v.close()


@pytest.mark.network
def test_forecast_grid_reaches_a_websocket_subscriber(view):
    mass = np.zeros((4, 5))
    mass[1, 2] = 0.6
    mass[2, 2] = 0.4
    sent = []

    def publish():
        sent.append(view.log_forecast(mass, -2.0, -1.04, 0.1, time.time_ns()))

    ch, payload = asyncio.run(_subscribe_and_receive(view, "/forecast", publish))
    assert ch["encoding"] == "protobuf" and ch["schemaName"] == "foxglove.Grid"
    assert payload in {g.encode() for g in sent}  # byte-identical to a grid we logged
    # and the grid carries our cells as float32, row-major [iy, ix]
    assert mass.astype(np.float32).tobytes() in payload


@pytest.mark.network
def test_json_belief_reaches_a_websocket_subscriber(view):
    belief = {"beta": [0.05, 10.0], "p": [0.2, 0.8], "goal_p": [1.0]}

    def publish():
        view.log("/belief", {**belief, "arr": np.array([1.0, np.nan])}, time.time_ns())

    ch, payload = asyncio.run(_subscribe_and_receive(view, "/belief", publish))
    assert ch["encoding"] == "json"
    assert json.loads(payload) == {**belief, "arr": [1.0, None]}


def test_scene_and_bad_input(view):
    view.log_scene({"h0": (1.0, 2.0)}, (0.0, 0.0, 1.5), 0.3, 1)
    with pytest.raises(ValueError, match="no foxglove JSON channel"):
        view.log("/nope", {}, 0)
    with pytest.raises(ValueError, match=r"\(ny, nx\)"):
        forecast_grid(np.zeros(5), 0.0, 0.0, 0.1, 0)
    with pytest.raises(ValueError, match="non-finite"):
        forecast_grid(np.full((2, 2), np.nan), 0.0, 0.0, 0.1, 0)
    with pytest.raises(ValueError, match="cell size"):
        forecast_grid(np.zeros((2, 2)), 0.0, 0.0, 0.0, 0)
    with pytest.raises(ValueError, match="cannot start the Foxglove server"):
        FoxgloveView(port=view.port)  # already taken
