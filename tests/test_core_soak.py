"""tools/core_soak.py: the pipeline core driven faster than real time reports its memory."""

from __future__ import annotations

import gc
import json
import math

import pytest

from companion.pipeline import Pipeline
from tools.core_soak import main


def test_core_soak_rows_are_meaningful(tmp_path):
    out = tmp_path / "core.json"
    gc.collect()
    others = sum(isinstance(o, Pipeline) for o in gc.get_objects())  # other tests' pipelines
    assert main(["--sim-s", "12", "--every-s", "6", "--trace", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["core_soak"]
    assert [r["sim_min"] for r in rows] == [0.0, 0.1, 0.2]
    last = rows[-1]
    assert last["plans"] == 61  # a replan every replan_period_s = 0.2 s: at 0, 0.2, ..., 12 s
    assert last["pipelines"] == others + 1  # the flight's; the warm-up pipeline is gone
    # the goals' stencil set and at least one heading's (~2 MB each in the demo room)
    assert last["stencil_sets"] >= 2 and 1.5 * last["stencil_sets"] < last["stencil_mb"]
    assert last["largest_memo"] <= last["stencil_sets"]
    assert last["numba_signatures"] >= 1
    assert math.isfinite(last["rss_mb"]) and last["rss_mb"] > 0
    # the sets built during the run are traced (sets shared from earlier tests are not; when
    # earlier tests built them all, none is built and the traced memory may shrink as their
    # garbage goes)
    built_mb = last["stencil_mb"] - rows[0]["stencil_mb"]
    if built_mb > 0:
        assert last["traced_mb"] - rows[0]["traced_mb"] >= built_mb
    assert "top_growth" in last and "top_growth" not in rows[0]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--sim-s", "0"], "--sim-s must be a positive number"),
        (["--every-s", "nan"], "--every-s must be a positive number"),
        (["--process", "--trace"], "--trace needs the core in this process"),
        (["--json", "/nonexistent/x.json"], "directory does not exist"),
    ],
)
def test_core_soak_bad_arguments_are_one_line(argv, message):
    with pytest.raises(SystemExit, match=message):
        main(argv)
