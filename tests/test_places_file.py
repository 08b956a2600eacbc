"""Places kept from one flight for the next (companion/places_file.py, issue 19 item 1)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from companion.errors import InputError
from companion.grid import Room
from companion.pipeline import Pipeline, PipelineSettings
from companion.places_file import load_places, save_places
from companion.predictor import Predictor
from companion.settings import PredictorSettings

ROOM = Room(-2.0, 1.66, -1.04, 2.62, 0.0, 2.0)
GOALS = np.array([[-0.17, 2.60], [0.83, -0.70]])
BOUND = np.array([0.1, 0.1, 0.05])
START = np.array([-0.27, 2.24, 1.5])


def test_places_round_trip_and_a_missing_file_is_none(tmp_path: Path) -> None:
    f = tmp_path / "places.json"
    assert load_places(f, ROOM).shape == (0, 2)
    save_places(f, [[1.2, -0.6], [-1.5, 2.0]], ROOM)
    np.testing.assert_array_equal(load_places(f, ROOM), [[1.2, -0.6], [-1.5, 2.0]])
    assert [p.name for p in tmp_path.iterdir()] == ["places.json"]  # no temporary left


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("not json", "not a places file"),
        ('{"format": "other", "version": 1}', "format"),
        ('{"format": "wary-places", "version": 2}', "version 2"),
        ('{"format": "wary-places", "version": 1, "room": [0, 1, 0, 1], "places_m": []}',
         "another room"),
        ('{"format": "wary-places", "version": 1, "room": [-2.0, 1.66, -1.04, 2.62], '
         '"places_m": [[9.0, 0.0]]}', "outside the room"),
        ('{"format": "wary-places", "version": 1, "room": [-2.0, 1.66, -1.04, 2.62], '
         '"places_m": [[NaN, 0.0]]}', "finite"),
        ('{"format": "wary-places", "version": 1, "room": [-2.0, 1.66, -1.04, 2.62], '
         '"places_m": [[true, 0.0]]}', "finite"),
        ('{"format": "wary-places", "version": 1, "room": [-2.0, 1.66, -1.04, 2.62], '
         '"places_m": "here"}', "list"),
    ],
)  # fmt: skip
def test_a_forged_or_broken_places_file_is_refused_with_its_reason(
    tmp_path: Path, text: str, match: str
) -> None:
    f = tmp_path / "places.json"
    f.write_text(text)
    with pytest.raises(InputError, match=match):
        load_places(f, ROOM)


def test_a_flood_of_places_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "places.json"
    room = [-2.0, 1.66, -1.04, 2.62]
    f.write_text(json.dumps({"format": "wary-places", "version": 1, "room": room,
                             "places_m": [[0.0, 0.0]] * 65}))  # fmt: skip
    with pytest.raises(InputError, match="at most 64"):
        load_places(f, ROOM)


def test_a_belief_starts_with_the_places_learned_before_and_explains_a_walk_back() -> None:
    place = np.array([1.3, -0.8])
    s = PredictorSettings()
    with_p = Predictor(s, ROOM, GOALS, places_m=[place])
    without = Predictor(s, ROOM, GOALS)
    assert with_p.belief.probs.shape[0] == without.belief.probs.shape[0] + 1
    # she walks straight at the place (no known goal that way)
    x = np.array([-0.5, 0.9])
    u = (place - x) / np.linalg.norm(place - x)
    for k in range(15):
        for p in (with_p, without):
            p.observe(0.1 * k, x + 0.05 * k * u)
    assert with_p.belief.goal_marginal()[-1] > 0.3  # the place's row
    assert with_p.belief.mean_log_beta() >= without.belief.mean_log_beta() - 1e-9
    with pytest.raises(ValueError, match="finite"):
        Predictor(s, ROOM, GOALS, places_m=[[np.nan, 0.0]])
    # at most `places` of them, the last ones
    few = Predictor(PredictorSettings(places=1), ROOM, GOALS, places_m=[[0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_array_equal(few.places_m, [[1.0, 1.0]])


def test_the_pipeline_collects_every_persons_places_one_per_spot() -> None:
    pipe = Pipeline(PipelineSettings(), ROOM, GOALS, BOUND, START, None, places_m=[[1.3, -0.8]])
    # a person stands 1.5 s at (-1.0, 0.5) (mocap jitter of 2 mm), then walks off east
    rng = np.random.default_rng(3)
    t = 0.0
    for _ in range(16):
        pipe.on_pose("a", t, np.array([-1.0, 0.5]) + rng.normal(0.0, 0.002, 2))
        t += 0.1
    for k in range(1, 20):
        pipe.on_pose("a", t, [-1.0 + 0.05 * k, 0.5])
        t += 0.1
    pipe.step(t)
    got = pipe.places_m()
    assert got.shape == (2, 2)
    np.testing.assert_allclose(got[0], [1.3, -0.8])
    assert np.hypot(*(got[1] - [-1.0, 0.5])) < 0.05


def test_the_core_process_pipeline_starts_with_the_daemons_places() -> None:
    from companion.daemon_core import _make

    init = {"settings": PipelineSettings(), "room": ROOM, "goals_m": GOALS, "bound_m": BOUND,
            "places_m": np.array([[1.3, -0.8]])}  # fmt: skip
    pipe = _make(init, START)
    np.testing.assert_array_equal(pipe.places_m(), [[1.3, -0.8]])
    assert pipe.status(0.0)["places_m"] == [[1.3, -0.8]]


def test_the_config_reads_its_places_file_and_refuses_a_forged_one(tmp_path: Path) -> None:
    import tomllib

    from companion.config import parse_config

    cfg_text = (Path(__file__).resolve().parents[1] / "companion/configs/demo.toml").read_text()
    good = tmp_path / "places.json"
    sc_room = parse_config(tomllib.loads(cfg_text), str(tmp_path / "c.toml")).scenario.room
    save_places(good, [[0.5, 1.0]], sc_room)
    data = tomllib.loads(cfg_text + '\n[places]\nfile = "places.json"\n')
    cfg = parse_config(data, str(tmp_path / "c.toml"))  # relative to the config's folder
    assert cfg.places_file == str(good) and cfg.places_m == ((0.5, 1.0),)
    good.write_text('{"format": "wary-places", "version": 1, "room": [0, 1, 0, 1], "places_m": []}')
    with pytest.raises(InputError, match=r"\[places\].*another room"):
        parse_config(data, str(tmp_path / "c.toml"))
    with pytest.raises(InputError, match=r"\[places\]"):
        parse_config(tomllib.loads(cfg_text + "\n[places]\nfiles = 1\n"), "c.toml")
