"""The ``rayfarm tradeoff JOB.toml`` subcommand: speed against accuracy on the user's own job.

Renders one of the job's frames at ``--scale`` × its resolution for every sampler ×
samples × supersampling of the grid, against a converged reference, and recommends
settings: the lowest RMSE within ``--budget`` seconds per full-size frame, or the
fastest within ``--target-error`` RMSE, or (neither) the lowest RMSE at the cost of
the job's current settings. Writes a report folder (:mod:`rayfarm.tradeoff.report`);
``--json`` ends stdout with one JSON object and nothing else there (progress goes to
stderr). A goal nothing meets: the report is still written, then
:class:`~rayfarm.tradeoff.recommend.GoalNotMet` (exit 1). User docs: docs/tradeoff.md.
"""

import argparse
import json
import math
import shlex
import sys
from pathlib import Path

DEFAULT_SCALE = 0.25


def _scale(text: str) -> float:
    """argparse type: a finite fraction in (0, 1]."""
    value = _number(text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], not {text}")
    return value


def _positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = _number(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, not {text}")
    return value


def _number(text: str) -> float:
    """A finite float (NaN and infinities are usage errors, exit 2)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, not {text}")
    return value


def register(subparsers) -> None:
    """Add ``tradeoff`` to the CLI."""
    p = subparsers.add_parser("tradeoff", help="measure speed against accuracy on a job's frame; recommend settings")
    p.add_argument("job", metavar="JOB.toml")
    p.add_argument("--frame", type=int, help="frame to measure (default: the job's first)")
    p.add_argument("--scale", type=_scale, default=DEFAULT_SCALE, metavar="S",
                   help=f"render at S x the job's resolution, 0 < S <= 1 (default {DEFAULT_SCALE})")
    goal = p.add_mutually_exclusive_group()
    goal.add_argument("--budget", type=_positive, metavar="SECONDS",
                      help="seconds per full-size frame: recommend the lowest RMSE within it")
    goal.add_argument("--target-error", type=_positive, metavar="E",
                      help="RMSE of AO: recommend the fastest settings at or below it")
    p.add_argument("--out", metavar="DIR", help="report folder (default: tradeoff-<job name>)")
    p.add_argument("--json", action="store_true", help="end stdout with one JSON object (progress on stderr)")
    p.add_argument("--quick", action="store_true", help="a smaller grid and reference (samples 1/4/16)")
    p.add_argument("--device", help="OpenCL device index or name substring (default: PoCL CPU)")
    p.set_defaults(func=cmd_tradeoff)


def _log(msg: str) -> None:
    """Progress: stderr, so stdout stays the result."""
    print(msg, file=sys.stderr, flush=True)


def cmd_tradeoff(args) -> int:
    """Load the job, measure, write the report, print the result; GoalNotMet last."""
    from rayfarm.scene.jobspec import load_job
    from rayfarm.tradeoff import report
    from rayfarm.tradeoff.jobview import job_view, pick_frame
    from rayfarm.tradeoff.recommend import GoalNotMet, summary
    from rayfarm.tradeoff.study import run_study

    job = load_job(args.job)
    frame = pick_frame(job, args.frame)
    out = report.default_out(job.name) if args.out is None else Path(args.out)
    report.check_out(out)
    view, prepare_for = job_view(job, frame, args.scale, args.device)
    _log(f"{job.name}: frame {frame} at {view.base.width}x{view.base.height} (scale {args.scale:g})")
    study = run_study(view, prepare_for, job, args.scale, budget=args.budget, target=args.target_error,
                      quick=args.quick, log=_log)
    report.write_report(study, out, command_line(args))
    line = summary(study.rows, study.recommendation)
    if args.json:
        print(json.dumps(report.study_json(study, out)), flush=True)
    else:
        print(f"{line}\nreport: {out}/tradeoff.md", flush=True)
    if not study.recommendation.met:
        raise GoalNotMet(f"{line}; the report is in {out}")
    return 0


def command_line(args) -> str:
    """The options that shaped the study, as a command line for the report."""
    words = ["rayfarm", "tradeoff", args.job, "--scale", f"{args.scale:g}"]
    for flag, value in (("--frame", args.frame), ("--budget", args.budget), ("--target-error", args.target_error)):
        if value is not None:
            words += [flag, f"{value:g}"]
    return shlex.join(words + (["--quick"] if args.quick else []))
