"""``wary predict``: replay a walk through the confidence-aware predictor and report, per update,
the posterior over beta and goals and how well the forecast explained where the person was 1 s
later."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.scenario import builtin_names, load_scenario
from companion.settings import PredictorSettings
from tools.replay import check_in_room, load_walk_spec, resample

if TYPE_CHECKING:  # the predictor pulls in numba: imported in run(), so --help answers at once
    from companion.predictor import Predictor

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Replay a walk through the predictor: per update, the posterior over beta (model "
        "confidence) and goals, and the log-likelihood of the person's actual position 1 s later "
        "under the forecast."
    )
    p.add_argument(
        "--walk",
        required=True,
        help="walk file (CSV t,x,y[,id], ROS 1/2 bag, wary's MCAP flight log, ETH obsmat, UCY, "
        "THOR CSV, the paper "
        "study's *_positions.pkl) or "
        "generate:KIND (straight, detour, triangle, turn-away)",
    )
    p.add_argument(
        "--scenario",
        default="paper-room",
        help=f"built-in scenario ({', '.join(builtin_names())}) or a TOML file [paper-room]",
    )
    p.add_argument("--topic", help="bag topic of the person (default: the bag's pose topic)")
    p.add_argument("--person", help="person id in a multi-person file (default: the longest; in "
                   "a flight log, the first seen)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed for generated walks [0]")
    p.add_argument("--dt", type=float, default=None, help="update period, s [0.1]")
    p.add_argument("--horizon", type=float, default=None, help="forecast horizon, s [4.0]")
    p.add_argument("--cell", type=float, default=None, help="forecast cell side, m [0.05]")
    p.add_argument("--epsilon", type=float, default=None, help="HMM smoothing per update [0.01]")
    p.add_argument("--json", type=Path, help="write the per-update report as one JSON object")
    p.add_argument("--plot", type=Path, help="write a PNG: walk, goals, forecasts, beta posterior")
    p.add_argument("--quiet", action="store_true", help="no progress bar or table")


def settings_from_args(
    args: argparse.Namespace, scenario_defaults: dict[str, Any] | None = None
) -> PredictorSettings:
    """Paper settings, then the scenario's [predictor] table (cell_m, horizon_s, dt_s, epsilon),
    then the flags."""
    s = PredictorSettings.paper()
    kw: dict[str, Any] = {}
    allowed = {"cell_m", "horizon_s", "dt_s", "epsilon", "heading_goal"}
    for key, value in (scenario_defaults or {}).items():
        if key not in allowed:
            raise ValueError(f"scenario [predictor]: unknown key {key!r}; known: {sorted(allowed)}")
        kw[key] = value
    for flag, field in (("dt", "dt_s"), ("horizon", "horizon_s"), ("cell", "cell_m")):
        v = getattr(args, flag)
        if v is not None:
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"--{flag} must be a positive number, got {v}")
            kw[field] = v
    if args.epsilon is not None:
        kw["epsilon"] = args.epsilon
    try:
        return s.with_(**kw) if kw else s
    except TypeError as exc:
        raise ValueError(f"predictor settings: {exc}") from None


def replay(
    predictor: Predictor,
    t_s: np.ndarray,
    xy_m: np.ndarray,
    lookahead_s: float = 1.0,
    keep_every: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Run the predictor over positions sampled at its dt; return the report of ``wary predict``.

    loglik_1s: log of the forecast's probability density (per m^2) at the person's actual
    position lookahead_s later, from the forecast step nearest that time; None when the walk ends
    before then.  ``keep_every`` > 0 also keeps every n-th forecast for plotting.
    """
    s = predictor.settings
    area = predictor.grid.cell_m**2
    rep: dict[str, Any] = {
        "t": [],
        "beta_values": predictor.betas.tolist(),
        "beta_posterior": [],
        "mean_log_beta": [],
        "goals": predictor.goals_m.tolist(),
        "goal_labels": [f"goal{i}" for i in range(predictor.goals_m.shape[0])]
        + (["heading"] if s.heading_goal else [])
        + (["places"] if s.places > 0 else []),  # every place she stood at, summed
        "goal_posterior": [],
        "loglik_1s": [],
        "speed_mps": [],
        "notes": [],
    }
    room = predictor.room
    out_t: list[float] = []  # updates with her outside the room, and how far out
    out_m = 0.0
    fast_t: list[float] = []  # updates with her speed estimate beyond the model's speed_max
    fast_mps = 0.0
    snapshots: list[tuple[float, Any]] = []
    it = range(len(t_s))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(t_s), unit="upd", file=sys.stderr, desc="predict")
    for i in it:
        t, xy = float(t_s[i]), xy_m[i]
        predictor.observe(t, xy)
        x, y = float(xy[0]), float(xy[1])
        past_m = max(room.x_min_m - x, x - room.x_max_m, room.y_min_m - y, y - room.y_max_m)
        if past_m > 0:
            out_t.append(t)
            out_m = max(out_m, past_m)
        if predictor.speed.raw_mps > s.speed_max_mps:
            fast_t.append(t)
            fast_mps = max(fast_mps, predictor.speed.raw_mps)
        j = i + round(lookahead_s / s.dt_s)
        ll: float | None = None
        if j < len(t_s):
            occ = predictor.forecast(t, xy)
            # the forecast step nearest lookahead_s (its clock follows her speed)
            k_ahead = min(occ.n_steps, max(1, round(lookahead_s / occ.dt_s)))
            ix0, ix1, iy0, iy1 = occ.cell_range(
                float(xy_m[j, 0]), float(xy_m[j, 0]), float(xy_m[j, 1]), float(xy_m[j, 1])
            )
            cell_p = occ.grid_at(k_ahead)[iy0:iy1, ix0:ix1].max()
            ll = float(math.log(max(cell_p, 1e-12) / area))
            if keep_every and i % keep_every == 0:
                snapshots.append((t, occ))
        rep["t"].append(t)
        rep["beta_posterior"].append(predictor.belief.beta_marginal().tolist())
        rep["mean_log_beta"].append(predictor.belief.mean_log_beta())
        rep["goal_posterior"].append(_goal_row(predictor))
        rep["loglik_1s"].append(ll)
        rep["speed_mps"].append(predictor.speed.used_mps)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    rep["places"] = [p.tolist() for p in predictor.places_m]
    if out_t:
        rep["notes"].append(
            f"outside the room in {len(out_t)} of {len(t_s)} updates (from t = {out_t[0]:.1f} s, "
            f"at most {100 * out_m:.0f} cm out): her forecast starts from the grid's nearest edge "
            "cells, and loglik_1s at a position past the grid's edge is read there"
        )
    if fast_t:
        rep["notes"].append(
            f"her speed estimate exceeds the model's speed_max {s.speed_max_mps:g} m/s in "
            f"{len(fast_t)} of {len(t_s)} updates (from t = {fast_t[0]:.1f} s, up to "
            f"{fast_mps:.2f} m/s): the forecast walks at most {s.speed_max_mps:g} m/s x "
            f"{s.forecast_speed_margin:g} and falls short of her (the pipeline forecasts such a "
            "person by reach instead)"
        )
    rep["_snapshots"] = snapshots
    return rep


#: Heading-goal note of the plot's legend (the predictor's goal "heading": Sec. III-C's goal set
#: plus her current direction; it has no fixed point, so the plot cannot mark it).
HEADING_GOAL_NOTE = 'goal "heading": she keeps her current direction (not a point)'


def plot_report(rep: dict[str, Any], xy_m: np.ndarray, scenario: Any, out: Path) -> None:
    """Write the PNG of ``wary predict --plot`` (see :func:`report_figure`)."""
    import matplotlib.pyplot as plt

    fig = report_figure(rep, xy_m, scenario)
    fig.savefig(out, dpi=110, bbox_inches="tight")  # "tight": the legend below the room
    plt.close(fig)


def report_figure(rep: dict[str, Any], xy_m: np.ndarray, scenario: Any) -> Any:
    """The figure: the walk with three forecasts (their times in the legend, one colour each)
    and the goals; beside it the posterior over beta."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 5.6))
    _forecast_panel(ax, rep, xy_m, scenario.room)
    _beta_panel(bx, rep)
    fig.tight_layout()
    return fig


def _forecast_panel(ax: Any, rep: dict[str, Any], xy_m: np.ndarray, room: Any) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    handles: list[Any] = []
    snaps = rep["_snapshots"]
    if snaps:
        pick = [snaps[int(round(q * (len(snaps) - 1)))] for q in (0.15, 0.5, 0.85)]
        for (t, occ), cm in zip(pick, ("Blues", "Oranges", "Greens"), strict=False):
            g = occ.grid
            mass = sum(occ.grid_at(k) for k in range(occ.n_steps + 1)) / (occ.n_steps + 1)
            ax.imshow(np.ma.masked_less(mass, 1e-4), origin="lower", cmap=cm, alpha=0.7, vmin=0,
                      extent=(g.x0_m, g.x_max_m, g.y0_m, g.y_max_m))  # fmt: skip
            handles.append(Patch(color=plt.get_cmap(cm)(0.7), label=f"forecast at t={t:.1f} s"))
    (walk,) = ax.plot(xy_m[:, 0], xy_m[:, 1], "k-", lw=1.2, label="walk")
    ax.plot(xy_m[0, 0], xy_m[0, 1], "ko", ms=5)
    goals = np.asarray(rep["goals"])
    (known,) = ax.plot(goals[:, 0], goals[:, 1], "r*", ms=14, label="known goals")
    handles = [walk, known, *handles]
    if "heading" in rep["goal_labels"]:
        handles.append(plt.Line2D([], [], ls="none", label=HEADING_GOAL_NOTE))
    ax.add_patch(plt.Rectangle((room.x_min_m, room.y_min_m), room.x_max_m - room.x_min_m,
                               room.y_max_m - room.y_min_m, fill=False, lw=1.5))  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlabel("x (east), m")
    ax.set_ylabel("y (north), m")
    ax.set_title("walk and forecast occupancy (mean over horizon) at three times")
    # below the room, in two columns: inside, it hid the walk
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=2, fontsize=8)


def _beta_panel(bx: Any, rep: dict[str, Any]) -> None:
    post = np.asarray(rep["beta_posterior"]).T
    t = np.asarray(rep["t"])
    betas = np.asarray(rep["beta_values"])
    bx.imshow(post, aspect="auto", origin="lower", extent=(t[0], t[-1], -0.5, len(betas) - 0.5),
              cmap="viridis", vmin=0, vmax=1)  # fmt: skip
    bx.set_yticks(range(len(betas)), [f"{b:.2g}" for b in betas])
    bx.set_xlabel("time, s")
    bx.set_ylabel("beta")
    bx.set_title("posterior over beta (model confidence)")
    bx2 = bx.twinx()
    bx2.plot(t, rep["mean_log_beta"], "w-", lw=1.5)
    bx2.set_ylabel("E[log beta] (white)")
    bx2.set_ylim(math.log(betas[0]) - 0.2, math.log(betas[-1]) + 0.2)


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    settings = settings_from_args(args, scenario.extra.get("predictor"))
    walk = load_walk_spec(args.walk, scenario, topic=args.topic, person=args.person, seed=args.seed)
    warning = check_in_room(walk, scenario.room)
    if warning:
        log.warning("%s", warning)
    t_s, xy_m = resample(walk, settings.dt_s)
    from companion.predictor import Predictor

    predictor = Predictor(settings, scenario.room, scenario.goals_m)
    rep = replay(
        predictor,
        t_s,
        xy_m,
        keep_every=max(1, len(t_s) // 12) if args.plot else 0,
        progress=not args.quiet,
    )
    snaps = rep.pop("_snapshots")
    for note in rep["notes"]:
        log.warning("%s", note)
    if not args.quiet:
        print(
            f"walk {walk.person_id!r} from {walk.source}: {walk.duration_s:.1f} s, "
            f"{len(t_s)} updates of {settings.dt_s:g} s; scenario {scenario.name}"
        )
        print("   t_s  E[log beta]  P(beta>=1)  top goal  loglik_1s")
        bv = np.asarray(rep["beta_values"])
        stride = max(1, len(t_s) // 20)
        for i in range(0, len(t_s), stride):
            gp = rep["goal_posterior"][i]
            top = int(np.argmax(gp))
            hi = float(np.asarray(rep["beta_posterior"][i])[bv >= 1.0].sum())
            ll = rep["loglik_1s"][i]
            lls = "   -" if ll is None else f"{ll:7.2f}"
            print(
                f"{rep['t'][i]:6.1f}  {rep['mean_log_beta'][i]:10.2f}  {hi:10.2f}  "
                f"{top:3d} ({gp[top]:.2f})  {lls}"
            )
    if args.json:
        args.json.write_text(json.dumps(rep))
        log.info("wrote %s", args.json)
    if args.plot:
        rep["_snapshots"] = snaps
        plot_report(rep, xy_m, scenario, args.plot)
        log.info("wrote %s", args.plot)
    return 0


def _goal_row(predictor: Predictor) -> list[float]:
    """Her goal posterior over the report's ``goal_labels``: the known goals, the heading goal,
    and the places she stood at summed into one (they come and go as she walks)."""
    gm = predictor.belief.goal_marginal()
    n_fixed = predictor.fixed_goal_rows
    tail = [float(gm[n_fixed:].sum())] if predictor.settings.places > 0 else []
    return gm[:n_fixed].tolist() + tail
