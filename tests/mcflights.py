"""Monte-Carlo flights kept as regression tests: one trial flown with older settings and with the
defaults (``tools.montecarlo_eval.replay``, lockstep, in-process)."""

from __future__ import annotations

from typing import Any

from companion.pipeline import PipelineSettings
from companion.scenario import Scenario, load_scenario


def before_and_now(
    seed: int, index: int, before: PipelineSettings
) -> tuple[Scenario, dict[str, Any], dict[str, Any]]:
    """(the paper room, trial ``index`` of ``seed`` flown with ``before``, with the defaults)."""
    from tools.evaluate import EvalSettings
    from tools.montecarlo_eval import replay

    base = load_scenario("paper-room")
    then = replay(seed, index, base, record=False, settings=EvalSettings(pipeline=before))
    return base, then, replay(seed, index, base, record=False)
