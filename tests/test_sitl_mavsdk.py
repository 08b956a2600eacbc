"""MAVSDK-Python 4.x (its own native MAVSDK core) flies ``wary sitl`` started as a real process.

The SITL sends to MAVSDK's UDP port as PX4 SITL does (``--mavlink udpout:127.0.0.1:PORT``, MAVSDK on
``udpin://127.0.0.1:PORT``).  Simulated time runs at 4x wall time so the flight takes a few wall
seconds; every wait is on a condition with a generous wall-clock timeout, and every assertion is on
what MAVSDK reports.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sitl import factory
from sitl.testing import free_udp_port

pytestmark = [pytest.mark.network, pytest.mark.slow]

mavsdk = pytest.importorskip("mavsdk")
REPO = Path(__file__).resolve().parents[1]
START_NED = (2.24, -0.27, 0.0)  # the paper's robot start (ENU -0.27, 2.24) on the floor
HOVER_NED = (2.24, -0.27, -1.0)
TARGET_NED = (1.8, 0.1, -1.2)


async def _wait_for(get, cond, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = await get()
        if cond(last):
            return last
        await asyncio.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}; last value {last!r}")


def _pos(pv) -> np.ndarray:
    return np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])


async def _fly(port: int, bound_ned: np.ndarray) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, PositionNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

    out: dict = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as drone:
        await drone.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await drone.first_autopilot(timeout_s=30.0)
        assert system is not None, "MAVSDK found no autopilot"
        assert await system.is_connected()
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        health = await _wait_for(
            tel.health,
            lambda h: h.is_armable and h.is_local_position_ok and h.is_home_position_ok,
            20.0,
            "health ok",
        )
        out["health"] = health
        pv = await tel.position_velocity_ned()
        assert _pos(pv) == pytest.approx(START_NED, abs=1e-3)
        # offboard before any setpoint: MAVSDK itself refuses (NO_SETPOINT_SET)
        with pytest.raises(OffboardError):
            await off.start()
        await act.arm()
        await _wait_for(tel.armed, bool, 10.0, "armed")
        await off.set_position_ned(PositionNedYaw(*HOVER_NED, 0.0))
        await off.start()
        await _wait_for(tel.flight_mode, lambda m: m == FlightMode.OFFBOARD, 10.0, "offboard")
        await _wait_for(
            tel.position_velocity_ned,
            lambda pv: np.all(np.abs(_pos(pv) - HOVER_NED) <= bound_ned),
            30.0,
            "hover",
        )
        assert await tel.landed_state() == LandedState.IN_AIR
        await off.set_position_ned(PositionNedYaw(*TARGET_NED, 0.0))
        await _wait_for(
            tel.position_velocity_ned,
            lambda pv: np.all(np.abs(_pos(pv) - TARGET_NED) <= bound_ned),
            30.0,
            "target",
        )
        await asyncio.sleep(1.0)  # 4 simulated seconds at the target
        out["at_target"] = _pos(await tel.position_velocity_ned())
        await off.stop()  # -> hold
        await _wait_for(tel.flight_mode, lambda m: m == FlightMode.HOLD, 10.0, "hold")
        await asyncio.sleep(0.5)
        out["holding"] = _pos(await tel.position_velocity_ned())
        await act.land()
        await _wait_for(tel.flight_mode, lambda m: m == FlightMode.LAND, 10.0, "land mode")
        await _wait_for(tel.armed, lambda a: not a, 30.0, "disarmed after landing")
        out["landed_state"] = await tel.landed_state()
        out["landed"] = _pos(await tel.position_velocity_ned())
    return out


def test_mavsdk_flies_wary_sitl():
    _vehicle, cert = factory.load_vehicle_and_certificate()
    b = cert.bound_m
    bound_ned = np.array([b[1], b[0], b[2]])  # (north, east, down) = (y, x, z) half-widths
    port = free_udp_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "sitl", "--mavlink", f"udpout:127.0.0.1:{port}",
         "--speedup", "4", "--start=-0.27,2.24,0"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[1]
        result = asyncio.run(asyncio.wait_for(_fly(port, bound_ned), timeout=150.0))
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            stdout, stderr = proc.communicate(timeout=20.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            stdout, stderr = proc.communicate()
    assert proc.returncode == 0, stderr
    assert np.all(np.abs(result["at_target"] - TARGET_NED) <= bound_ned)
    assert np.all(np.abs(result["holding"] - TARGET_NED) <= bound_ned)
    assert result["landed"][2] == pytest.approx(0.0, abs=1e-3)
    assert int(result["landed_state"]) == 1  # ON_GROUND
    lines = stdout.splitlines()
    assert any("mode=OFFBOARD" in line and "armed=yes" in line for line in lines)
    assert "wary sitl: counters" in stdout and '"bound_violations": 0' in stdout


async def _takeoff_with_params(port: int, ap) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    out: dict = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as drone:
        await drone.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await drone.first_autopilot(timeout_s=30.0)
        assert system is not None
        act, tel, par = ActionAsync(system), TelemetryAsync(system), ParamAsync(system)
        out["alt_before"] = await act.get_takeoff_altitude()
        await act.set_takeoff_altitude(0.7)  # PARAM_SET MIS_TAKEOFF_ALT
        out["alt_after"] = await act.get_takeoff_altitude()
        out["sys_id"] = await par.get_param_int("MAV_SYS_ID")  # PX4 bytewise int32
        all_params = await par.get_all_params()
        out["names"] = {p.name for p in all_params.float_params} | {
            p.name for p in all_params.int_params
        }
        await act.arm()
        await act.takeoff()  # NAV_TAKEOFF with NaN altitude: MIS_TAKEOFF_ALT

        async def altitude_m() -> float:
            return -float((await tel.position_velocity_ned()).position.down_m)

        await _wait_for(
            altitude_m,
            lambda z: abs(z - 0.7) < 0.02,
            30.0,
            "takeoff altitude",
        )
        await _wait_for(tel.flight_mode, lambda m: m == FlightMode.HOLD, 10.0, "hold after takeoff")
        await act.land()
        await _wait_for(tel.armed, lambda a: not a, 30.0, "disarmed after landing")
    return out


def test_mavsdk_params_takeoff_and_land():
    from sitl.mavlink_endpoint import MavlinkEndpoint
    from sitl.runner import SitlThread

    vehicle, cert = factory.load_vehicle_and_certificate()
    ap = factory.make_autopilot(vehicle, cert)
    port = free_udp_port()
    with SitlThread(MavlinkEndpoint(ap, f"udpout:127.0.0.1:{port}"), speedup=4.0) as st:
        out = asyncio.run(asyncio.wait_for(_takeoff_with_params(port, ap), timeout=120.0))
        assert st.error is None
    assert out["alt_before"] == pytest.approx(1.0)
    assert out["alt_after"] == pytest.approx(0.7)
    assert out["sys_id"] == 1
    assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "MAV_SYS_ID"} <= out["names"]
    assert not ap.armed and ap.position_enu_m[2] == 0.0
    assert ap.sim.bound_violations == 0
