"""The ``eval`` and ``report`` sub-commands of ``nudgeseg``.

``nudgeseg eval --sequence rocks --trials 25 --methods nudgeseg,passive-fh --workers 2
--out DIR`` runs trials into ``DIR/results.jsonl`` (resumable: run it again to finish a
killed run); ``nudgeseg eval --all --out DIR`` runs every table (I-III; every method but pwc-flow);
``nudgeseg report DIR`` writes ``DIR/report.md`` and ``DIR/report.html``.

:func:`add_parsers` adds both to the ``nudgeseg`` parser; :func:`main` runs them on their
own (``python -m nudgeseg.eval.cli_eval eval ...``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["add_parsers", "build_settings", "build_blocks", "cmd_eval", "cmd_report", "main"]


def _add_eval_args(p: argparse.ArgumentParser) -> None:
    from nudgeseg.cli_config import add_method_args, add_world_args, bounded_int
    from nudgeseg.eval.methods import METHODS
    from nudgeseg.eval.runner import MAX_WORKERS
    from nudgeseg.eval.sequences import DEFAULT_TRIALS, MAX_TRIALS, SEQUENCES
    from nudgeseg.robot.sim_robot import ROBOTS

    what = p.add_argument_group("what to run")
    what.add_argument(
        "--sequence",
        action="append",
        default=None,
        metavar="NAME",
        help=f"sequence ({', '.join(SEQUENCES)}) or an object folder; repeat or separate "
        "with commas for several",
    )
    what.add_argument(
        "--all",
        action="store_true",
        help="every table: all methods but pwc-flow on the four sequences (Tables I-II) and "
        "the flow-noise study on grassmoss (Table III)",
    )
    what.add_argument(
        "--trials",
        type=bounded_int("--trials", 1, MAX_TRIALS),
        default=DEFAULT_TRIALS,
        help="trials per sequence (seeds 1000+)",
    )
    what.add_argument(
        "--methods",
        default=None,
        help=f"comma-separated methods, 'all' (the default: every method but the without-* "
        f"ones) or 'additions' (every without-* method): {', '.join(METHODS)}",
    )
    what.add_argument(
        "--noise",
        default="none",
        help="flow noise of Eqs. (10)-(11): 'none', 'table3' (all of Table III) or a list "
        "such as M5,M10,A20 (M = eps_M in %%, A = eps_A in degrees)",
    )
    how = p.add_argument_group("how to run")
    how.add_argument("--out", required=True, help="run folder (results.jsonl, trials/, report)")
    how.add_argument(
        "--workers",
        type=bounded_int("--workers", 1, MAX_WORKERS),
        default=1,
        help="worker processes (1 = this one)",
    )
    how.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run on a Ray cluster at ADDRESS ('auto', 'ray://host:10001') or 'local'",
    )
    how.add_argument(
        "--retry-failed",
        action="store_true",
        help="run every trial again that failed before (by default only those whose failure "
        "was an error of the machine, such as a full disk, are run again)",
    )
    how.add_argument("--no-progress", action="store_true", help="no progress bar")
    how.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    sim = p.add_argument_group("simulation")
    add_world_args(sim, sensor=False)
    sim.add_argument(
        "--robot",
        default="arm",
        choices=tuple(ROBOTS),
        help="embodiment of nudgeseg, its ablations and the passive frames",
    )
    add_method_args(sim, budget_help="NudgeSeg's nudge budget (every active method's)")
    sim.add_argument("--ycb-dir", default=None, help="folder of YCB objects (or $NUDGESEG_YCB_DIR)")


def add_parsers(subparsers: Any) -> None:
    """Add the ``eval`` and ``report`` sub-commands to an ``add_subparsers()`` object."""
    p = subparsers.add_parser(
        "eval", help="run the evaluation (Tables I-III) in the simulator, resumably"
    )
    _add_eval_args(p)
    p.set_defaults(func=cmd_eval)

    r = subparsers.add_parser("report", help="write report.md / report.html of a run folder")
    r.add_argument("dir", help="run folder written by 'nudgeseg eval'")
    from nudgeseg.cli_config import bounded_int

    r.add_argument(
        "--gallery-limit",
        type=bounded_int("--gallery-limit", 0, 1_000_000),
        default=None,
        help="at most this many trials in the HTML gallery (default all), worst first",
    )
    r.set_defaults(func=cmd_report)


def build_settings(args: argparse.Namespace) -> Any:
    """The :class:`~nudgeseg.eval.methods.EvalSettings` of the command line.

    Raises
    ------
    ValueError
        On an unknown robot, a bad image size or budget, or a missing YCB folder.
    """
    from nudgeseg.cli_config import configs_from_args
    from nudgeseg.eval.methods import EvalSettings
    from nudgeseg.robot.sim_robot import embodiment

    embodiment(args.robot)
    world, method = configs_from_args(args)
    ycb = args.ycb_dir if args.ycb_dir is not None else os.environ.get("NUDGESEG_YCB_DIR")
    if ycb:
        if not Path(ycb).is_dir():
            raise ValueError(f"YCB folder {ycb!r} (--ycb-dir / $NUDGESEG_YCB_DIR) does not exist")
        ycb = str(Path(ycb).resolve())
    return EvalSettings(world=world, method=method, robot=args.robot, ycb_dir=ycb or None)


def build_blocks(args: argparse.Namespace) -> tuple[Any, ...]:
    """The :class:`~nudgeseg.eval.runner.Block` s of the command line.

    Raises
    ------
    ValueError
        On neither or both of ``--sequence`` and ``--all``, ``--noise`` with ``--all``, an
        unknown method or a bad noise setting.
    """
    from nudgeseg.eval.methods import (
        DEFAULT_METHODS,
        TABLE_III_NOISE,
        NoiseSetting,
        resolve_methods,
    )
    from nudgeseg.eval.runner import NOT_IN_TABLES, Block, all_tables_blocks

    methods = resolve_methods(args.methods) if args.methods else DEFAULT_METHODS
    if args.all:
        if args.sequence:
            raise ValueError("give either --all or --sequence, not both")
        if args.noise not in ("none", "table3"):
            raise ValueError(f"--all runs Table III's noise settings; drop --noise {args.noise!r}")
        blocks = []
        for b in all_tables_blocks():
            ms = tuple(m for m in b.methods if m in methods)
            if ms:
                blocks.append(dataclasses.replace(b, methods=ms))
        if not blocks:
            raise ValueError(
                f"--methods {args.methods!r} leaves nothing of --all to run (--all leaves out "
                f"{', '.join(NOT_IN_TABLES)}; run those with --sequence)"
            )
        return tuple(blocks)
    if not args.sequence:
        raise ValueError("give --sequence NAME (or several) or --all")
    seqs = tuple(s.strip() for item in args.sequence for s in item.split(",") if s.strip())
    if not seqs:
        raise ValueError(f"--sequence {args.sequence!r} names no sequence")
    if args.noise == "table3":
        noises = TABLE_III_NOISE
    else:
        noises = tuple(dict.fromkeys(NoiseSetting.parse(t) for t in args.noise.split(",")))
    return (Block(seqs, methods, noises),)


def cmd_eval(args: argparse.Namespace) -> int:
    """Run the evaluation the arguments describe; write the report unless told not to.

    Exit status 0 if every planned trial has a result, 1 if any failed (now or in an
    earlier run, not retried); bad input is refused before any work (2).
    """
    from nudgeseg.eval.runner import RESULTS_NAME, run_eval
    from nudgeseg.sim.gl import require_renderer

    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    settings = build_settings(args)
    blocks = build_blocks(args)
    require_renderer()
    summary = run_eval(
        args.out,
        blocks,
        trials=args.trials,
        settings=settings,
        workers=args.workers,
        ray_address=args.ray,
        retry_failed=args.retry_failed,
        progress=not args.no_progress,
        argv=sys.argv,
    )
    for line in summary.problems:
        print(f"nudgeseg eval: warning: {line}", file=sys.stderr)
    retried = (
        f", {summary.retried} of them failed before and were retried" if summary.retried else ""
    )
    print(
        f"nudgeseg eval: {summary.planned_keys} trials planned, {summary.skipped_keys} already "
        f"done, {summary.written} run now ({summary.failed} failed{retried}) in "
        f"{summary.seconds:.1f} s -> {summary.out}/results.jsonl",
        flush=True,
    )
    if summary.failed_before:
        print(
            f"nudgeseg eval: {summary.failed_before} planned trials failed in an earlier run "
            "and were not run again (their failure is a property of the scene or method); "
            "--retry-failed runs them again",
            file=sys.stderr,
        )
    if summary.failed_total:
        print(
            f"nudgeseg eval: {summary.failed_total} of {summary.planned_keys} trials failed; "
            f'their errors are the lines with "status": "error" in {summary.out / RESULTS_NAME}',
            file=sys.stderr,
            flush=True,
        )
    if not args.no_report:
        from nudgeseg.eval.report import write_report

        rep = write_report(summary.out)
        print(f"report: {rep.markdown} and {rep.html}")
    return summary.exit_status


def cmd_report(args: argparse.Namespace) -> int:
    """Write ``report.md``, ``report.html`` and the plots of a run folder."""
    from nudgeseg import io
    from nudgeseg.eval.report import write_report
    from nudgeseg.eval.runner import RESULTS_NAME, ResultsFile

    if Path(args.dir).is_dir():
        io.check_output_dir(args.dir, what="the run folder")
        rf = ResultsFile(Path(args.dir) / RESULTS_NAME)
        rf.latest()
        for line in rf.problems():
            print(f"nudgeseg report: warning: {line}", file=sys.stderr)
    rep = write_report(args.dir, gallery_limit=args.gallery_limit)
    print(f"report of {rep.rows} results: {rep.markdown} and {rep.html}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``eval`` or ``report`` without the rest of the ``nudgeseg`` command line."""
    from nudgeseg.cli import EXIT_BAD_INPUT, run_command
    from nudgeseg.sim.gl import set_aside_unknown_value

    set_aside_unknown_value()
    parser = argparse.ArgumentParser(prog="nudgeseg", description=__doc__.splitlines()[0])
    add_parsers(parser.add_subparsers(dest="command", required=True))
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
    return run_command(args)


if __name__ == "__main__":
    sys.exit(main())
