"""The daemon's pure pieces and its refusals: config, takeoff ramp, compact forecast, latency
stats, the plan cell, the CLI's one-line errors, no autopilot, and stopping while waiting."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import tomllib
from pathlib import Path

import numpy as np
import pytest

from companion.config import CONFIG_DIR, load_config, parse_config
from companion.daemon import LatencyStats, PlanCell, ramp_plan, state_key, static_plan
from companion.daemon_core import compact_forecast
from companion.errors import InputError
from companion.pipeline import Pipeline, PipelineSettings
from companion.scenario import load_scenario
from companion.zenoh_io import build_config
from tools.demo import with_standing_tail

REPO = Path(__file__).resolve().parents[1]


def _demo_data() -> dict:
    return tomllib.loads((CONFIG_DIR / "demo.toml").read_text())


def test_shipped_demo_config_loads():
    cfg = load_config("demo")
    assert cfg.scenario.name == "demo-crossing"
    assert cfg.goal_enu_m == (1.2, 0.8, 1.5)
    assert cfg.takeoff_alt_m == 1.5
    assert cfg.mavlink.setpoint_rate_hz == 50.0
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert json.loads(build_config(cfg.zenoh).get_json("mode")) == "peer"
    assert cfg.flight.start_on == "first_pose"


def test_inline_scenario_tables_and_passthrough():
    data = {
        "room": {"x_m": [-2.0, 1.66], "y_m": [-1.04, 2.62]},
        "human": {"goals": [[-0.17, 2.6]]},
        "robot": {"start": [-0.27, 2.24, 1.5], "goal": [-0.27, -0.8, 1.5]},
        "zenoh": {
            "mode": "client",
            "connect": ["tls/router.lab:7447"],
            "tls": {"root_ca_certificate": "/etc/ca.pem"},
            "access_control": {"enabled": True, "default_permission": "deny"},
        },
        "flight": {"goal": [0.0, 0.0, 1.0], "takeoff_alt_m": 1.2},
    }
    cfg = parse_config(data)
    assert cfg.goal_enu_m == (0.0, 0.0, 1.0) and cfg.takeoff_alt_m == 1.2
    assert cfg.zenoh.mode == "client"
    assert cfg.zenoh.json5["transport/link/tls"] == {"root_ca_certificate": "/etc/ca.pem"}
    assert cfg.zenoh.json5["access_control"]["default_permission"] == "deny"


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"bogus": 1}, "unknown keys"),
        ({"scenario": 3}, "expected a name or path"),
        ({"scenario": "no-such-scenario"}, "neither a file nor a built-in"),
        ({"room": {"x_m": [0, 1], "y_m": [0, 1]}}, "not both"),
        ({"drone_id": "bad id!"}, "drone_id"),
        ({"mavlink": {"url": "serial:/dev/ttyS0"}}, "MAVLink URL"),
        ({"mavlink": {"setpoint_rate_hz": float("nan")}}, "setpoint_rate_hz"),
        ({"mavlink": {"setpoint_rate_hz": 0.5}}, "setpoint_rate_hz"),
        ({"mavlink": {"heartbeat_timeout_s": -1}}, "heartbeat_timeout_s"),
        ({"mavlink": {"system_id": 0}}, "system_id"),
        ({"mavlink": {"system_id": True}}, "system_id"),
        ({"flight": {"goal": [9.0, 0.0, 1.0]}}, "outside the room"),
        ({"flight": {"goal": [0.0, "x", 1.0]}}, "goal"),
        ({"flight": {"takeoff_alt_m": 5.0}}, "takeoff_alt_m"),
        ({"flight": {"start_on": "whenever"}}, "start_on"),
        ({"flight": {"arm": "yes"}}, "arm"),
        ({"flight": {"arm": False, "takeoff": True}}, "needs arm"),
        ({"failsafe": {"person_lost_after_s": 0}}, "person_lost_after_s"),
        ({"pipeline": {"method": "fixed:-1"}}, "unknown method"),
        ({"pipeline": {"preset": "brave"}}, "preset: expected one of paper, cautious, got 'brave'"),
        ({"pipeline": {"preset": 1}}, "preset: expected one of paper, cautious, got 1"),
        ({"zenoh": {"mode": "mesh"}}, "zenoh mode"),
        ({"zenoh": {"tls": "yes"}}, "must be a table"),
        ({"log": {"path": 5}}, "path"),
        ({"foxglove": {"port": 70000}}, "port"),
        ({"flight": 3}, "must be a table"),
    ],
)
def test_bad_config_is_one_clear_error(patch, message):
    data = _demo_data()
    for k, v in patch.items():
        if isinstance(v, dict) and isinstance(data.get(k), dict):
            data[k] = {**data[k], **v}
        else:
            data[k] = v
    with pytest.raises(InputError, match=message):
        parse_config(data, "demo.toml")


def test_config_pipeline_preset_reaches_the_daemons_pipeline_settings():
    from companion.daemon import _pipeline_settings

    data = _demo_data()
    default = _pipeline_settings(parse_config(data))
    dnf = (default.nearfield_horizon_s, default.nearfield_accel_mps2, default.nearfield_n_sigma)
    assert dnf == (1.0, 0.5, 1.0) and default.predictor.forecast_speed_margin == 1.1
    data["pipeline"] = {**data.get("pipeline", {}), "preset": "cautious"}
    cfg = parse_config(data)
    ps = _pipeline_settings(cfg)
    assert cfg.preset == "cautious"
    nf = (ps.nearfield_horizon_s, ps.nearfield_accel_mps2, ps.nearfield_n_sigma)
    assert nf == (2.0, 0.3, 1.0)
    assert (ps.predictor.forecast_speed_margin, ps.predictor.heading_tau_s) == (2.0, 0.2)
    assert ps.planner.fallback == "escape" and default.planner.fallback == "minimax"
    # the scenario's safety numbers still override the preset's planner
    assert ps.planner.p_th == cfg.scenario.p_th and ps.method == cfg.method


def test_config_without_a_scenario_is_refused():
    with pytest.raises(InputError, match="needs scenario"):
        parse_config({"drone_id": "d0"})


def test_config_file_garbage(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe not toml [[[")
    with pytest.raises(InputError, match="cannot read|not valid TOML"):
        load_config(bad)
    bad.write_text("drone_id = \n")
    with pytest.raises(InputError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(InputError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


def test_ramp_plan_climbs_at_the_speed_limit_and_holds():
    a, b = np.array([0.5, 0.2, 0.0]), np.array([0.5, 0.2, 1.5])
    plan = ramp_plan(a, b, 0.25, 100.0)
    assert plan.duration_s == pytest.approx(6.0)
    p, v = plan.sample(103.0)
    np.testing.assert_allclose(p, [0.5, 0.2, 0.75])
    np.testing.assert_allclose(v, [0.0, 0.0, 0.25])
    p, v = plan.sample(200.0)
    np.testing.assert_allclose(p, b)
    np.testing.assert_allclose(v, 0.0)
    assert ramp_plan(b, b, 0.25, 0.0).duration_s == 0.0
    with pytest.raises(ValueError):
        ramp_plan(a, b, 0.0, 0.0)


def test_plan_cell_and_latency_stats():
    cell = PlanCell(static_plan(np.zeros(3), 0.0))
    plan, meta = cell.get()
    assert plan.kind == "hold" and meta.plan_id == 0
    assert static_plan(np.ones(3), 1.0, "land").kind == "land"
    stats = LatencyStats()
    assert stats.summary() == {"count": 0.0}
    stats.e2e_s.extend([0.01, 0.02, 0.03, 0.2])
    s = stats.summary()
    assert s["count"] == 4 and s["e2e_p50_ms"] == pytest.approx(25.0)
    assert s["e2e_max_ms"] == pytest.approx(200.0)
    assert state_key("d0", "plan") == "wary/drones/d0/plan"


def test_compact_forecast_keeps_the_mass():
    sc = load_scenario("demo-crossing")
    # the model's forecast alone (the defaults' near-field adds its mass-1 disc over 1 s)
    p = Pipeline(PipelineSettings(nearfield_horizon_s=0.0), sc.room, sc.goals_m,
                 [0.05, 0.05, 0.05], sc.robot_start_m, sc.robot_goal_m)  # fmt: skip
    assert compact_forecast(p) == ({}, None)
    for k in range(6):
        p.on_pose("h0", 0.1 * k, np.array([-0.3, -0.95 + 0.1 * k]))
    p.step(0.5)
    obj, peak = compact_forecast(p)
    assert obj["nx"] == peak.shape[1] and obj["ny"] == peak.shape[0]
    assert obj["total_mass"][0] == pytest.approx(1.0, abs=1e-3)
    cells = np.array(obj["peak"])
    assert len(cells) > 0 and np.all(cells[:, 2] >= 1e-3)
    # the most likely cell at the start is where she is
    ix, iy = int(np.argmax(peak) % peak.shape[1]), int(np.argmax(peak) // peak.shape[1])
    assert abs(obj["x0_m"] + (ix + 0.5) * obj["cell_m"] - (-0.3)) < 0.6
    assert iy >= 0


def test_standing_tail_continues_the_walk():
    from tools.walkgen import generate

    w = generate("straight", load_scenario("demo-crossing"), seed=0)
    t = with_standing_tail(w, 5.0)
    assert t.t_s[-1] - t.t_s[0] == pytest.approx(w.t_s[-1] - w.t_s[0] + 5.0, abs=0.1)
    assert np.all(np.diff(t.t_s) > 0)
    assert np.max(np.abs(t.xy_m[len(w.t_s) :] - w.xy_m[-1])) < 0.005


def _wary(*argv: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "tools.cli", *argv], capture_output=True,
                          text=True, env=env, timeout=timeout_s)  # fmt: skip


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["companion", "--config", "/no/such.toml"], "cannot read companion config"),
        (["companion", "--config", "demo", "--mavlink", "udp:nohost"], "MAVLink URL"),
        (["companion", "--config", "demo", "--foxglove", "99999"], "port"),
        (["companion", "--config", "demo", "--drone-id", "a/b"], "drone-id"),
        (["companion", "--config", "demo", "--wait-for-person", "-1"], "wait-for-person"),
        (["demo", "--walk", "/no/such/walk.csv"], "no such file"),
        (["demo", "--json", "/no/such/dir/out.json"], "does not exist"),
        (["demo", "--scenario", "nowhere"], "neither a file nor a built-in"),
    ],
)
def test_cli_garbage_is_one_line_and_exit_2(argv, message, capsys):
    from tools.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.network
def test_no_autopilot_is_a_clear_error_and_sigterm_while_waiting_exits_cleanly(tmp_path):
    cfg = tmp_path / "c.toml"
    text = (CONFIG_DIR / "demo.toml").read_text().replace("autopilot_timeout_s = 60.0",
                                                          "autopilot_timeout_s = 1.0")  # fmt: skip
    cfg.write_text(text.replace('scenario = "demo-crossing"', 'scenario = "demo-crossing"'))

    def ports() -> tuple[str, str]:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u, socket.socket() as t:
            u.bind(("127.0.0.1", 0))
            t.bind(("127.0.0.1", 0))
            return str(u.getsockname()[1]), str(t.getsockname()[1])

    udp, tcp = ports()
    r = _wary("companion", "--config", str(cfg), "--mavlink", f"udpin:127.0.0.1:{udp}",
              "--listen", f"tcp/127.0.0.1:{tcp}", "--log", str(tmp_path / "a.mcap"),
              "--allow-unsigned")  # fmt: skip
    assert r.returncode == 1
    assert "no autopilot heartbeat" in r.stdout and "summary" in r.stdout
    # SIGTERM while waiting for the autopilot: a clean exit with the summary
    udp, tcp = ports()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "companion", "--config", "demo", "--mavlink",
         f"udpin:127.0.0.1:{udp}", "--listen", f"tcp/127.0.0.1:{tcp}", "--log", "",
         "--allow-unsigned"],
        stdout=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    lines: list[str] = []
    got = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if "waiting_autopilot" in line:
                got.set()

    th = threading.Thread(target=read, daemon=True)
    th.start()
    assert got.wait(30.0)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(20.0) == 0
    th.join(5.0)
    assert any("stop requested" in s for s in lines)
    assert any("summary" in s for s in lines)
