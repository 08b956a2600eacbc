"""``wary eval``: the closed-loop lockstep evaluation, one flight or a whole study."""

from __future__ import annotations

import argparse
import glob
import json
import logging
import math
import re
import shlex
import sys
from dataclasses import replace
from pathlib import Path

from companion.errors import InputError
from companion.pipeline import ESCAPE_REACTIONS, PRESETS, PipelineSettings, parse_method
from companion.scenario import builtin_names, load_scenario
from companion.settings import PredictorSettings
from tools.backend import BACKENDS, Backend, import_distributed
from tools.evaluate import EvalSettings, run_one
from tools.faults import add_arguments as add_fault_arguments
from tools.faults import from_args as faults_from_args
from tools.faults import reaction_settings
from tools.replay import check_in_room, load_walk_spec

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Closed-loop, lockstep, faster than real time: a replayed person, the companion's pipeline "
        "core, and the SITL's dynamics and FaSTrack controller in-process.  One flight (--walk, "
        "--method), a study (--walks, --methods, --out), a crossing study of a scene file "
        "(--crossings, --out) or the paper's reproduction "
        "(--reproduce-paper --out)."
    )
    p.add_argument(
        "--scenario",
        default="paper-room",
        help=f"built-in ({', '.join(builtin_names())}) or a TOML file [paper-room]",
    )
    p.add_argument("--walk", help="one walk: a file or generate:KIND (straight, detour, ...)")
    p.add_argument("--method", default="infer", help="infer, fixed:0.05, fixed:10 [infer]")
    p.add_argument("--walks", help="a study: a directory or a glob of walk files (a directory "
                   "of the paper study's logs: its *_metrics.txt are the paper's drone's results, "
                   "reported beside ours, not walks)")  # fmt: skip
    p.add_argument(
        "--methods",
        default=None,
        help="methods of a study [infer,fixed:0.05,fixed:10; --crossings: infer]",
    )
    p.add_argument("--crossings", metavar="FILE_OR_GLOB",
                   help="a crossing study: in each scene file (THÖR, ETH/UCY, any file with many "
                   "people that tools/walkio reads), the drone crosses the path of every walk of "
                   "at least 4 m and 5 s (at most --max-crossings per file, every k-th), "
                   "perpendicular, timed to meet her, inside the --scenario's room; only she is "
                   "replayed (docs/crossings.md); needs --out")  # fmt: skip
    p.add_argument("--max-crossings", type=int, default=12, metavar="N",
                   help="--crossings: flights per scene file [12]")  # fmt: skip
    p.add_argument("--reproduce-paper", action="store_true", help="the paper's 3 x 16 x 3 study")
    p.add_argument("--walkers", type=int, default=16, help="generated walkers per environment")
    p.add_argument("--seed", type=int, default=0, help="seed of generated walks [0]")
    p.add_argument("--disturbance", default="none", help="none, gusts, worst, overload:F")
    p.add_argument("--workers", type=int, default=None, help="processes [all cores]")
    p.add_argument("--json", type=Path, help="one flight: write its metrics here")
    p.add_argument("--out", type=Path, help="a study: directory for metrics.json, report, plots")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--monte-carlo", type=int, metavar="N",
                   help="N randomised flights: violation rate with its 95 %% interval vs P_th "
                   "(docs/montecarlo.md); --json OUT for the numbers")  # fmt: skip
    p.add_argument("--mc-replay", type=int, metavar="I",
                   help="with --monte-carlo: fly trial I of --seed again, alone")  # fmt: skip
    p.add_argument("--on-escape", default="widen", metavar="|".join(ESCAPE_REACTIONS),
                   help="tracking error outside E: widen, land, none [widen]")  # fmt: skip
    p.add_argument("--preset", default="paper", choices=PRESETS,
                   help="the companion's settings: paper (the defaults: the paper's system, our "
                   "predictor additions and a 1 s near-field) or cautious (a 2 s near-field, a "
                   "faster forecast, the escape fallback; reaches fewer goals; "
                   "docs/montecarlo.md) [paper]")  # fmt: skip
    p.add_argument("--nearfield", metavar="T_S[,A_MPS2[,N_SIGMA]]",
                   help="companion option: the kinematic near-field over the first T_S seconds "
                   "(acceleration bound A, N_SIGMA tracker sigmas; companion/nearfield.py) "
                   "[the preset's: 1,0.5,1; cautious 2,0.3,1; 0 turns it off]")  # fmt: skip
    p.add_argument("--forecast-margin", type=float, metavar="M",
                   help="companion option: the forecast walks at M times her estimated speed "
                   "(PredictorSettings.forecast_speed_margin, >= 1) "
                   "[the preset's: 1.1; cautious 2.0]")  # fmt: skip
    p.add_argument("--heading-tau", type=float, metavar="S",
                   help="companion option: time constant of her heading estimate, seconds "
                   "(PredictorSettings.heading_tau_s) "
                   "[the preset's: 0.7; cautious 0.2]")  # fmt: skip
    p.add_argument("--human-model", default="wary", choices=HUMAN_MODELS,
                   help="companion option: wary (the known goals, a heading goal, a goal at "
                   "infinity along her recent heading, and the places she stood at: the "
                   "defaults) or paper (the paper's exact model: the known goals only, every "
                   "step scored, standing too) "
                   "[wary]")  # fmt: skip
    p.add_argument("--oracle", nargs="?", const="all", metavar="H_S",
                   help="evaluation floor, never flown: the planner gets her true future as its "
                   "forecast (no H_S), or its own forecast plus her truth over the first H_S "
                   "seconds (tools/oracle.py, docs/montecarlo.md) [off]")  # fmt: skip
    add_study_arguments(p)
    add_fault_arguments(p)


def add_study_arguments(p: argparse.ArgumentParser) -> None:
    """Where a study's flights run and its checkpoint (``tools/backend.py``, docs/eval.md)."""
    g = p.add_argument_group("running a study (docs/eval.md)")
    g.add_argument("--backend", default="local", choices=BACKENDS,
                   help="local: a process pool on this machine; dask: Dask tasks on a "
                   "LocalCluster of --workers processes, or on --scheduler [local]")  # fmt: skip
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="--backend dask: a running Dask scheduler [a LocalCluster]")  # fmt: skip
    g.add_argument("--resume", type=Path, metavar="DIR",
                   help="continue the killed study whose outputs are in DIR (its --out, or the "
                   "directory of its --json): fly only what its checkpoint lacks")  # fmt: skip


CHECKPOINT_NAME = "flights.jsonl"  # a study's checkpoint in its --out directory


def study_backend(args: argparse.Namespace) -> Backend:
    """``--backend``, ``--workers``, ``--scheduler`` as a ``tools.backend.Backend``."""
    backend = Backend(
        kind=getattr(args, "backend", "local") or "local",
        workers=args.workers,
        scheduler=getattr(args, "scheduler", None),
    )
    if backend.kind == "dask":
        import_distributed()  # a clear error now, not after the checkpoint is started
    return backend


def out_checkpoint(args: argparse.Namespace) -> tuple[Path, bool]:
    """A ``--out`` study's checkpoint and whether to resume it; ``--resume DIR`` is its
    ``--out`` (``--out`` may then be left out)."""
    resume = getattr(args, "resume", None)
    if resume is not None:
        if args.out is None:
            args.out = resume
        elif args.out.resolve() != resume.resolve():
            raise InputError(f"--resume {resume} and --out {args.out}: the same directory, "
                             "the one of the study to continue")  # fmt: skip
    if args.out is None:
        raise InputError("a study needs --out DIR")
    return args.out / CHECKPOINT_NAME, resume is not None


def json_checkpoint(json_path: Path | None, resume: Path | None) -> tuple[Path | None, bool]:
    """A ``--json`` study's checkpoint, ``NAME.flights.jsonl`` beside ``--json NAME.json``
    (None without ``--json``), and whether to resume it from ``--resume DIR``."""
    if json_path is None:
        if resume is not None:
            raise InputError("--resume DIR: give the study's --json FILE too (its checkpoint "
                             "is beside it)")  # fmt: skip
        return None, False
    path = json_path.with_name(f"{json_path.stem}.{CHECKPOINT_NAME}")
    if resume is not None and resume.resolve() != path.parent.resolve():
        raise InputError(f"--resume {resume}: the directory of --json {json_path}")
    return path, resume is not None


_RESUME_RE = re.compile(r"\s--resume(?:=|\s+)\S+")


def study_command(command: str) -> str:
    """The study's command line as recorded in its outputs: without ``--resume DIR`` (a
    resumed study is the same study)."""
    return _RESUME_RE.sub("", command)


HUMAN_MODELS = ("wary", "paper")  # --human-model: with or without the heading goal


def predictor_settings(
    args: argparse.Namespace, base: PredictorSettings | None = None
) -> PredictorSettings:
    """``base`` (the companion's predictor) with ``--forecast-margin`` / ``--heading-tau`` /
    ``--human-model``."""
    kw: dict[str, float | bool | int] = {}
    model = getattr(args, "human_model", "wary")
    if model not in HUMAN_MODELS:
        raise InputError(f"--human-model {model!r}: one of {', '.join(HUMAN_MODELS)}")
    if model == "paper":  # the paper's goals and its Bayes update of every step, standing too
        kw["heading_goal"] = False
        kw["standing_is_evidence"] = True
        kw["places"] = 0
    for flag, name in (("forecast_margin", "forecast_speed_margin"),
                       ("heading_tau", "heading_tau_s")):  # fmt: skip
        v = getattr(args, flag, None)
        if v is not None:
            kw[name] = v
    try:
        return (base or PredictorSettings.paper()).with_(**kw)
    except ValueError as exc:
        raise InputError(f"--forecast-margin / --heading-tau: {exc}") from None


def oracle_forecast(text: str | None) -> str:
    """``--oracle [H_S]`` as ``EvalSettings.forecast`` ("model" when the flag is absent)."""
    if text is None:
        return "model"
    if text == "all":
        return "oracle"
    try:
        h = float(text)
    except ValueError:
        raise InputError(f"--oracle {text!r}: expected a number of seconds (or no value)") from None
    if not (math.isfinite(h) and h > 0):
        raise InputError(f"--oracle {text!r}: the horizon must be a positive number of seconds")
    return f"oracle:{h:g}"


def nearfield_settings(text: str | None) -> dict[str, float]:
    """``--nearfield T_S[,A_MPS2[,N_SIGMA]]`` as ``PipelineSettings`` keywords (validated there)."""
    if text is None:
        return {}
    names = ("nearfield_horizon_s", "nearfield_accel_mps2", "nearfield_n_sigma")
    parts = [x.strip() for x in text.split(",")]
    if not 1 <= len(parts) <= 3:
        raise InputError(f"--nearfield {text!r}: expected T_S[,A_MPS2[,N_SIGMA]]")
    out: dict[str, float] = {}
    for name, part in zip(names, parts, strict=False):
        try:
            out[name] = float(part)
        except ValueError:
            raise InputError(f"--nearfield {text!r}: {part!r} is not a number") from None
    return out


def _methods(text: str) -> list[str]:
    ms = [m.strip() for m in text.split(",") if m.strip()]
    if not ms:
        raise InputError("--methods is empty")
    for m in ms:
        parse_method(m)
    return ms


def _walk_files(spec: str) -> list[Path]:
    """The walk files of ``--walks`` (a directory or a glob), without the paper study's
    ``*_metrics.txt`` (the paper's drone's results beside each ``*_positions.pkl``)."""
    p = Path(spec)
    files = (
        sorted(x for x in p.iterdir() if x.is_file())
        if p.is_dir()
        else [Path(x) for x in sorted(glob.glob(spec))]
    )
    files = [f for f in files if not f.name.endswith("_metrics.txt")]
    if not files:
        raise InputError(f"--walks {spec!r}: no files")
    return files


def _crossing_files(spec: str) -> list[Path]:
    """The scene files of ``--crossings`` (a file or a glob; not a directory)."""
    p = Path(spec)
    if p.is_dir():
        raise InputError(f"--crossings {spec!r}: a directory; give the scene file(s), a file or "
                         "a glob (e.g. '../shared/data/thor/*.csv')")  # fmt: skip
    files = [Path(x) for x in sorted(glob.glob(spec))] if not p.is_file() else [p]
    files = [f for f in files if not f.is_dir()]
    if not files:
        raise InputError(f"--crossings {spec!r}: no such file")
    return files


def _scene_name(f: Path, taken: set[str]) -> str:
    """A short name for a scene file in the report and the plots' file names."""
    name = f.stem if f.stem != "obsmat" else f"{f.parent.name}"
    while name in taken:
        name = f"{f.parent.name}-{name}"
    taken.add(name)
    return name


def run_crossings(args: argparse.Namespace, settings: EvalSettings, command: str) -> int:
    """``--crossings``: every scene file's crossing tasks x methods, report and plots."""
    from tools.crossing import (
        CrossingJob,
        CrossingRule,
        SceneChoice,
        check_scene_in_room,
        choose_tasks,
        crossing_report,
        run_crossing_job,
    )
    from tools.study import run_jobs, write_report
    from tools.walkio import load_walks

    clash = [flag for flag, on in (("--walks", args.walks), ("--walk", args.walk),
             ("--reproduce-paper", args.reproduce_paper),
             ("--monte-carlo", args.monte_carlo is not None),
             ("--mc-replay", args.mc_replay is not None)) if on]  # fmt: skip
    if clash:
        raise InputError(f"--crossings is a study of its own: not with {', '.join(clash)}")
    checkpoint, resume = out_checkpoint(args)
    rule = CrossingRule(max_per_file=args.max_crossings)
    scenario = load_scenario(args.scenario)
    methods = _methods(args.methods or "infer")
    jobs: list[CrossingJob] = []
    choices: list[SceneChoice] = []
    envs: list[str] = []
    taken: set[str] = set()
    for f in _crossing_files(args.crossings):
        walks = load_walks(f)
        check_scene_in_room(walks, scenario, str(f))
        ch = choose_tasks(walks, scenario, str(f), rule)
        env = _scene_name(f, taken)
        choices.append(ch)
        envs.append(env)
        for task in ch.tasks:
            for m in methods:
                jobs.append(CrossingJob(env, args.scenario, str(f), task, m, settings))
    if not args.quiet:
        for env, ch in zip(envs, choices, strict=True):
            log.info("%s: %d persons, %d long enough, %d with a crossing task, flying every %s: "
                     "%d", env, ch.persons, ch.eligible, ch.buildable, ch.every,
                     len(ch.tasks))  # fmt: skip
    results = run_jobs(jobs, progress=not args.quiet, fn=run_crossing_job, checkpoint=checkpoint,
                       resume=resume, backend=study_backend(args))  # fmt: skip
    rows = write_report(results, args.out, command)
    with (args.out / "report.md").open("a") as fh:
        fh.write("\n".join(crossing_report(results, choices, envs)) + "\n")
    (args.out / "crossings.json").write_text(json.dumps(
        [{"scene": env, "file": ch.source, "persons": ch.persons, "eligible": ch.eligible,
          "with_task": ch.buildable, "every": ch.every, "skipped": ch.skipped,
          "tasks": [t.describe() for t in ch.tasks]}
         for env, ch in zip(envs, choices, strict=True)], indent=1))  # fmt: skip
    if not args.quiet:
        print((args.out / "report.md").read_text())
        log.info("wrote %s/metrics.json, crossings.json, report.md and plots", args.out)
    bad = sum(r["violations"] for r in rows if r["method"] == "infer")
    return 0 if bad == 0 else 1


def run(args: argparse.Namespace) -> int:
    from tools.study import Job, paper_jobs, run_jobs, write_report

    base = PipelineSettings.preset(getattr(args, "preset", "paper"))
    settings = EvalSettings(
        disturbance=args.disturbance,
        seed=args.seed,
        pipeline=replace(
            base,
            predictor=predictor_settings(args, base.predictor),
            **reaction_settings(args),
            **nearfield_settings(getattr(args, "nearfield", None)),
        ),
        faults=faults_from_args(args),
        forecast=oracle_forecast(getattr(args, "oracle", None)),
    )
    from sitl.disturbance import make_disturbance
    from sitl.factory import load_vehicle_and_certificate

    make_disturbance(args.disturbance, load_vehicle_and_certificate()[0])  # validate early
    command = study_command(
        getattr(args, "command_line", None)
        or "wary eval " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    )
    backend = study_backend(args)  # validate early
    if getattr(args, "crossings", None) is not None:
        return run_crossings(args, settings, command)
    if args.monte_carlo is not None or args.mc_replay is not None:
        from tools.montecarlo_eval import run_cli as run_monte_carlo

        return run_monte_carlo(args, settings, command)
    if args.reproduce_paper or args.walks:
        checkpoint, resume = out_checkpoint(args)
        if args.reproduce_paper:
            if args.walkers < 1:
                raise InputError("--walkers must be at least 1")
            jobs = paper_jobs(args.walkers, settings, seed0=args.seed)
        else:
            scenario = load_scenario(args.scenario)
            methods = _methods(args.methods or "infer,fixed:0.05,fixed:10")
            jobs = []
            for f in _walk_files(args.walks):
                warning = check_in_room(load_walk_spec(str(f), scenario), scenario.room)
                if warning and not args.quiet:
                    log.warning("%s", warning)
                for m in methods:
                    jobs.append(Job(scenario.name, args.scenario, f.name, str(f), 0, m, settings))
        results = run_jobs(jobs, progress=not args.quiet, checkpoint=checkpoint, resume=resume,
                           backend=backend)  # fmt: skip
        rows = write_report(results, args.out, command)
        if not args.quiet:
            print((args.out / "report.md").read_text())
            log.info("wrote %s/metrics.json, report.md and plots", args.out)
        bad = sum(r["violations"] for r in rows if r["method"] == "infer")
        return 0 if bad == 0 else 1
    if not args.walk:
        raise InputError("give --walk FILE (one flight), --walks (a study) or --reproduce-paper")
    if getattr(args, "resume", None) is not None or backend.kind != "local":
        raise InputError("--resume and --backend are for a study; --walk flies one flight here")
    scenario = load_scenario(args.scenario)
    parse_method(args.method)
    walk = load_walk_spec(args.walk, scenario, seed=args.seed)
    warning = check_in_room(walk, scenario.room)
    if warning:
        log.warning("%s", warning)
    res = run_one(scenario, walk, args.method, settings)
    res["walk"] = Path(args.walk).name if not args.walk.startswith("generate:") else args.walk
    for note in res["notes"]:
        log.info("note: %s", note)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    if not args.quiet:
        for k in ("min_distance_m", "travel_time_s", "reached_goal", "violations",
                  "max_tracking_error_m", "plans", "fallbacks", "forecast_p99_ms",
                  "forecast_max_ms", "forecast_cpu_max_ms", "realtime_factor"):  # fmt: skip
            print(f"{k:22s} {res.get(k, '-')}")
        if res["faults"] != "none" or not res["guarantee_holds"]:
            for k in ("faults", "poses_dropped", "poses_swapped", "reactions", "guarantee_holds",
                      "max_observed_error_m", "landing_at_s"):  # fmt: skip
                print(f"{k:22s} {res[k]}")
    return 0
