"""Monte-Carlo flights kept as regression tests: one trial flown with older settings and with the
defaults (``tools.montecarlo_eval.replay``, lockstep, in-process)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from companion.pipeline import PipelineSettings
from companion.planner import PlannerSettings
from companion.scenario import Scenario, load_scenario
from companion.settings import PredictorSettings


def fourth_sitting(predictor: dict[str, Any] | None = None, **kw: Any) -> PipelineSettings:
    """The defaults of the fourth sitting (before her cruise speed, the heading spread and the
    way round her, docs/montecarlo.md "Seeds 65-67"), with ``predictor`` and ``kw`` on top: the
    flights kept from then fail again only with all of those mechanisms taken back."""
    pred = PredictorSettings(speed_cruise_tau_s=0.0, heading_spread_quanta=0, **(predictor or {}))
    planner = replace(PlannerSettings.paper(), round_her=False)
    return PipelineSettings(predictor=pred, planner=planner, **kw)


def before_and_now(
    seed: int, index: int, before: PipelineSettings
) -> tuple[Scenario, dict[str, Any], dict[str, Any]]:
    """(the paper room, trial ``index`` of ``seed`` flown with ``before``, with the defaults)."""
    from tools.evaluate import EvalSettings
    from tools.montecarlo_eval import replay

    base = load_scenario("paper-room")
    then = replay(seed, index, base, record=False, settings=EvalSettings(pipeline=before))
    return base, then, replay(seed, index, base, record=False)
