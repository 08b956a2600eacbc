"""``wary calibrate --from-log``: our CSV logs and PX4 ULog (written here byte by byte to the
ULog spec, read back by the real pyulog), and their garbage."""

import json
import struct

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.logfit import NOT_A_GUARANTEE, read_log
from tools.cli import main


def _csv(tmp_path, rows, header="t,ref_x,ref_y,ref_z,x,y,z"):
    p = tmp_path / "log.csv"
    p.write_text(header + "\n" + "".join(",".join(str(v) for v in r) + "\n" for r in rows))
    return p


def _track(n=200):
    t = np.arange(n) * 0.01
    ref = np.stack([0.25 * t, np.zeros(n), np.full(n, 1.5)], 1)
    err = np.stack([0.05 * np.sin(3 * t), -0.08 * np.cos(2 * t), 0.02 * np.sin(t)], 1)
    return t, ref, err


def test_csv_estimate_and_cli(tmp_path, capsys):
    t, ref, err = _track()
    p = _csv(tmp_path, np.column_stack([t, ref, ref + err]))
    est = read_log(p)
    np.testing.assert_allclose(est.max_abs_m, np.abs(err).max(axis=0), atol=1e-12)
    np.testing.assert_allclose(est.estimate_m, 1.25 * np.abs(err).max(axis=0), atol=1e-12)
    assert est.axes == ("x", "y", "z") and est.samples == 200
    js = tmp_path / "e.json"
    assert main(["calibrate", "--from-log", str(p), "--json", str(js), "--margin", "0.5"]) == 0
    out = capsys.readouterr().out
    assert NOT_A_GUARANTEE in out
    d = json.loads(js.read_text())
    assert d["guarantee"] is False and d["kind"] == "empirical estimate"
    assert d["estimate_m"][1] == pytest.approx(1.5 * 0.08, rel=1e-3)


@pytest.mark.parametrize(
    ("header", "rows", "match"),
    [
        ("t,ref_x,ref_y,x,y,z", [[0, 0, 0, 0, 0, 0]], r"lacks column\(s\) \['ref_z'\]"),
        ("t,ref_x,ref_y,ref_z,x,y,z", [[0, 0, 0, "abc", 0, 0, 0]], "not a number"),
        ("t,ref_x,ref_y,ref_z,x,y,z", [], "no data rows"),
        ("t,ref_x,ref_y,ref_z,x,y,z", [[i * 0.1, 0, 0, 0, 0, 0, 0] for i in range(5)], "only 5"),
        (
            "t,ref_x,ref_y,ref_z,x,y,z",
            [[1.0 - i * 0.1, 0, 0, 0, 0, 0, 0] for i in range(12)],
            "backwards",
        ),
        ("t,ref_x,ref_y,ref_z,x,y,z", [[i, "nan", 0, 0, 0, 0, 0] for i in range(12)], "only 0"),
    ],
)
def test_bad_csv(tmp_path, header, rows, match):
    with pytest.raises(CalibrationError, match=match):
        read_log(_csv(tmp_path, rows, header))


def test_missing_and_binary_logs(tmp_path, capsys):
    with pytest.raises(CalibrationError, match="no such log"):
        read_log(tmp_path / "nope.csv")
    b = tmp_path / "b.csv"
    b.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(CalibrationError, match="UTF-8"):
        read_log(b)
    assert main(["calibrate", "--from-log", str(b)]) == 2
    assert "UTF-8" in capsys.readouterr().err


# ---- a minimal ULog writer (ULog spec: header, B flags, F formats, A subscriptions, D data) ----


def _msg(kind, payload):
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _write_ulog(path, topics):
    """topics: {name: (["float x", ...], [(timestamp_us, (values...)), ...])}"""
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", 0))
    out += _msg("B", bytes(16) + struct.pack("<QQQ", 0, 0, 0))
    for name, (fields, _rows) in topics.items():
        fmt = name + ":uint64_t timestamp;" + "".join(f + ";" for f in fields)
        out += _msg("F", fmt.encode())
    for msg_id, name in enumerate(topics):
        out += _msg("A", struct.pack("<BH", 0, msg_id) + name.encode())
    items = []
    for msg_id, (fields, rows) in enumerate(topics.values()):
        n_floats = sum(int(f.split("[")[1].split("]")[0]) if "[" in f else 1 for f in fields)
        for ts, vals in rows:
            assert len(vals) == n_floats
            payload = struct.pack("<HQ", msg_id, ts) + struct.pack(f"<{n_floats}f", *vals)
            items.append((ts, _msg("D", payload)))
    for _, m in sorted(items, key=lambda x: x[0]):
        out += m
    path.write_bytes(bytes(out))
    return path


def _ulog_rows():
    t, ref, err = _track(300)
    ts = (t * 1e6).astype(int) + 1_000_000
    pos = [(int(a), tuple(ref[i] + err[i])) for i, a in enumerate(ts)]
    sp = [(int(a) - 500, tuple(ref[i])) for i, a in enumerate(ts)]  # setpoint just before
    return err, pos, sp


def test_ulog_trajectory_setpoint(tmp_path, capsys):
    err, pos, sp = _ulog_rows()
    p = _write_ulog(
        tmp_path / "f.ulg",
        {
            "vehicle_local_position": (["float x", "float y", "float z"], pos),
            "trajectory_setpoint": (["float[3] position"], sp),
        },
    )
    est = read_log(p)
    assert est.frame == "PX4 local NED" and est.axes == ("north", "east", "down")
    np.testing.assert_allclose(est.max_abs_m, np.abs(err).max(axis=0), atol=1e-5)
    assert main(["calibrate", "--from-log", str(p)]) == 0
    assert "ESTIMATE, NOT A GUARANTEE" in capsys.readouterr().out


def test_ulog_legacy_setpoint_topic(tmp_path):
    err, pos, sp = _ulog_rows()
    p = _write_ulog(
        tmp_path / "f.ulg",
        {
            "vehicle_local_position": (["float x", "float y", "float z"], pos),
            "vehicle_local_position_setpoint": (["float x", "float y", "float z"], sp),
        },
    )
    np.testing.assert_allclose(read_log(p).max_abs_m, np.abs(err).max(axis=0), atol=1e-5)


def test_bad_ulogs(tmp_path):
    _err, pos, _sp = _ulog_rows()
    p = _write_ulog(
        tmp_path / "n.ulg", {"vehicle_local_position": (["float x", "float y", "float z"], pos)}
    )
    with pytest.raises(CalibrationError, match="neither trajectory_setpoint"):
        read_log(p)
    q = _write_ulog(tmp_path / "e.ulg", {"trajectory_setpoint": (["float[3] position"], [])})
    with pytest.raises(CalibrationError, match="no vehicle_local_position"):
        read_log(q)
    g = tmp_path / "g.ulg"
    g.write_bytes(b"ULog\x00garbage")
    with pytest.raises(CalibrationError, match="not a readable PX4 ULog"):
        read_log(g)
