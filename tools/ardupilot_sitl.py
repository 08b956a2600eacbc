"""ArduPilot's own Copter SITL (``arducopter``) as the vehicle: start, wait until ready, stop.

``arducopter`` (``../shared/ardupilot/``, docs/ardupilot.md) runs in a scratch directory (it
writes ``eeprom.bin``, ``logs/`` and ``terrain/`` where it runs) and serves MAVLink on TCP
127.0.0.1:5760 + 10 x instance; the instance is picked so that its ports are free.

The room frame (ENU, metres) is mapped onto ArduPilot's local NED frame, whose origin is its EKF
origin: the EKF takes its origin from the first GPS fix, and ``SIM_INIT_LAT_OFS`` /
``SIM_INIT_LON_OFS`` shift the simulated GPS by an offset for the first 20 s of simulated time
(ArduPilot's own means of putting the origin away from the takeoff point).  With the offset set
to minus the room start, the vehicle boots at the room's start point in LOCAL_POSITION_NED.

Booting (EKF3 aligned, GPS used, pre-arm checks good) takes about 42 s of simulated time, so it
boots at ``boot_speedup`` (10: about 4 s wall) and is then set to ``flight_speedup`` (1: real
time, what the companion's real-time loop and the tracking bound are about) with the
``SIM_SPEEDUP`` parameter, over a connection that is closed before the companion connects.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.errors import InputError

log = logging.getLogger(__name__)

SHARED_BIN = Path(__file__).resolve().parents[1].parent / "shared" / "ardupilot" / "arducopter"
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M, HOME_HEADING_DEG = -35.363261, 149.165230, 584.0, 0.0
EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial, as ArduPilot's LOCATION_SCALING_FACTOR
BASE_PORT = 5760
PREARM_GOOD = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK in SYS_STATUS health
EKF_READY_FLAGS = 0x10 | 0x200  # EKF_POS_HORIZ_ABS | EKF_PRED_POS_HORIZ_ABS
INSTANCES = range(20, 100)


def find_binary(path: str | os.PathLike[str] | None = None) -> Path:
    """``path``, else ``../shared/ardupilot/arducopter``; InputError if it is not executable."""
    p = Path(path) if path is not None else SHARED_BIN
    if not (p.is_file() and os.access(p, os.X_OK)):
        raise InputError(f"no executable ArduPilot SITL at {p} (give one with --ardupilot-bin)")
    return p.resolve()


def defaults_file(binary: Path) -> Path:
    """The ``copter.parm`` beside the binary (ArduPilot's autotest defaults for ``+``)."""
    parm = binary.parent / "copter.parm"
    if not parm.is_file():
        raise InputError(f"no copter.parm beside {binary} (ArduPilot's Tools/autotest one)")
    return parm


def origin_offset_deg(start_enu_m: tuple[float, float]) -> tuple[float, float]:
    """(SIM_INIT_LAT_OFS, SIM_INIT_LON_OFS) in degrees that put the EKF origin so that the
    vehicle at home is at ``start_enu_m`` (east, north) in the local frame."""
    east_m, north_m = start_enu_m
    if not (math.isfinite(east_m) and math.isfinite(north_m)):
        raise InputError(f"room start must be finite, got {start_enu_m}")
    lat_deg = -math.degrees(north_m / EARTH_RADIUS_M)
    lon_deg = -math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return lat_deg, lon_deg


def ports_free(instance: int) -> bool:
    for port in range(BASE_PORT + 10 * instance, BASE_PORT + 10 * instance + 4):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def free_instance(start: int | None = None) -> int:
    """An instance number whose four TCP ports are free (from ``start``, else by pid)."""
    first = start if start is not None else INSTANCES[os.getpid() % len(INSTANCES)]
    for k in range(len(INSTANCES)):
        i = INSTANCES[(first - INSTANCES[0] + k) % len(INSTANCES)]
        if ports_free(i):
            return i
    raise RuntimeError("no free ArduPilot SITL instance (ports 5960-6753 all taken)")


@dataclass(frozen=True)
class ArduSettings:
    binary: Path
    work_dir: Path
    start_enu_m: tuple[float, float] = (0.0, 0.0)
    instance: int | None = None
    boot_speedup: float = 10.0
    flight_speedup: float = 1.0
    ready_timeout_s: float = 60.0  # wall
    params: tuple[tuple[str, float], ...] = ()  # more parameters for the defaults file


class ArduCopterSitl:
    """One ``arducopter`` process; ``start()`` then ``wait_ready()``; ``stop()`` (idempotent)."""

    def __init__(self, settings: ArduSettings) -> None:
        for name in ("boot_speedup", "flight_speedup"):
            v = getattr(settings, name)
            if not (math.isfinite(v) and 0.1 <= v <= 50.0):
                raise InputError(f"ArduPilot SITL {name} must be in [0.1, 50], got {v}")
        self.settings = settings
        self.instance = free_instance(settings.instance)
        self.port = BASE_PORT + 10 * self.instance
        self.proc: subprocess.Popen[bytes] | None = None
        self.boot_s: float | None = None  # wall seconds from start to ready

    @property
    def url(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    def _write_params(self) -> Path:
        lat, lon = origin_offset_deg(self.settings.start_enu_m)
        path = self.settings.work_dir / "wary-origin.parm"
        lines = [f"SIM_INIT_LAT_OFS {lat:.10f}", f"SIM_INIT_LON_OFS {lon:.10f}"]
        for name, value in self.settings.params:
            if not (name.isascii() and name.replace("_", "").isalnum() and math.isfinite(value)):
                raise InputError(f"bad ArduPilot parameter {name!r} = {value!r}")
            lines.append(f"{name} {value:g}")
        path.write_text("\n".join(lines) + "\n")
        return path

    def start(self) -> None:
        s = self.settings
        s.work_dir.mkdir(parents=True, exist_ok=True)
        parms = f"{defaults_file(s.binary)},{self._write_params()}"
        home = f"{HOME_LAT_DEG},{HOME_LON_DEG},{HOME_ALT_M},{HOME_HEADING_DEG}"
        argv = [str(s.binary), "--model", "+", "--speedup", f"{s.boot_speedup:g}",
                "--defaults", parms, f"-I{self.instance}", "-w", "--home", home]  # fmt: skip
        self._out = open(s.work_dir / "arducopter.out", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            argv, cwd=s.work_dir, stdout=self._out, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
        self._t0 = time.monotonic()
        log.info("arducopter instance %d started (pid %d) in %s", self.instance,
                 self.proc.pid, s.work_dir)  # fmt: skip

    def wait_ready(self, say: Callable[[str], None] = log.info) -> float:
        """Until its EKF uses GPS and its pre-arm checks pass; then ``flight_speedup``.  Says
        each EKF/GPS line of the autopilot as progress.  Returns the wall seconds taken."""
        conn = self._connect()
        try:
            self._wait_ekf(conn, say)
            self._set_speedup(conn, self.settings.flight_speedup)
        finally:
            conn.close()
        self.boot_s = time.monotonic() - self._t0
        say(f"ArduPilot SITL ready after {self.boot_s:.1f} s (speedup now "
            f"{self.settings.flight_speedup:g})")  # fmt: skip
        return self.boot_s

    def _connect(self) -> Any:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        deadline = self._t0 + 10.0
        while True:
            self._check_alive()
            try:
                conn = mavutil.mavlink_connection(self.url, source_system=250, autoreconnect=False)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"arducopter did not open {self.url} within 10 s") from None
                time.sleep(0.2)
        if conn.wait_heartbeat(timeout=10.0) is None:
            raise RuntimeError(f"no heartbeat from arducopter on {self.url} within 10 s")
        return conn

    def _wait_ekf(self, conn: Any, say: Callable[[str], None]) -> None:
        for msg_id in (1, 193):  # SYS_STATUS, EKF_STATUS_REPORT at 2 Hz
            conn.mav.command_long_send(1, 1, 511, 0, msg_id, 500_000, 0, 0, 0, 0, 0)
        deadline = time.monotonic() + self.settings.ready_timeout_s
        prearm = ekf = False
        while not (prearm and ekf):
            self._check_alive()
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"arducopter not ready within {self.settings.ready_timeout_s:g} s "
                    f"(pre-arm good {prearm}, EKF position {ekf}); see "
                    f"{self.settings.work_dir / 'arducopter.out'}"
                )
            msg = conn.recv_match(type=["STATUSTEXT", "SYS_STATUS", "EKF_STATUS_REPORT"],
                                  blocking=True, timeout=0.5)  # fmt: skip
            if msg is None:
                continue
            kind = msg.get_type()
            if kind == "STATUSTEXT" and ("EKF" in msg.text or "GPS" in msg.text):
                say(f"ArduPilot SITL {time.monotonic() - self._t0:5.1f} s: {msg.text}")
            elif kind == "SYS_STATUS":
                prearm = bool(msg.onboard_control_sensors_health & PREARM_GOOD)
            elif kind == "EKF_STATUS_REPORT":
                ekf = (int(msg.flags) & EKF_READY_FLAGS) == EKF_READY_FLAGS

    def _set_speedup(self, conn: Any, speedup: float) -> None:
        from pymavlink import mavutil

        for _ in range(5):
            conn.mav.param_set_send(1, 1, b"SIM_SPEEDUP", speedup,
                                    mavutil.mavlink.MAV_PARAM_TYPE_REAL32)  # fmt: skip
            got = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            if got is not None and got.param_id == "SIM_SPEEDUP":
                if abs(got.param_value - speedup) < 1e-3:
                    return
        raise RuntimeError(f"arducopter did not take SIM_SPEEDUP {speedup:g}")

    def _check_alive(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            code = None if self.proc is None else self.proc.returncode
            raise RuntimeError(
                f"arducopter exited (status {code}); see "
                f"{self.settings.work_dir / 'arducopter.out'}"
            )

    def dataflash_logs(self) -> list[Path]:
        return sorted((self.settings.work_dir / "logs").glob("*.BIN"))

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._out.close()
        self.proc = None


def available(path: str | os.PathLike[str] | None = None) -> str | None:
    """None if an arducopter can be run, else why not (for a test's skip reason)."""
    try:
        find_binary(path)
    except InputError as exc:
        return str(exc)
    return None


def remove_scratch(work_dir: Path) -> None:
    """The SITL's own files (eeprom, terrain); its DataFlash logs are kept."""
    for name in ("eeprom.bin", "terrain"):
        p = work_dir / name
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        elif p.exists():
            p.unlink()
