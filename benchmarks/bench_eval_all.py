"""Wall time of the full evaluation, ``nudgeseg eval --all`` (a benchmark, not a test).

Runs every table (Tables I-II: all methods on the four sequences; Table III: flow noise
on grassmoss) with ``--trials`` trials at 800 x 600, writes the report and prints the
wall time, the time each method took (summed over workers) and Tables I-III as Markdown
for the README. Goal (issue): <= 45 min on a 2-core machine for the four sequences x 25
trials of NudgeSeg; ``--methods nudgeseg --no-table3`` times exactly that (without
``--no-table3`` the Table III noise trials of nudgeseg come along).

    python benchmarks/bench_eval_all.py --out /tmp/nudgeseg-all [--workers 2] [--trials 25]
        [--methods nudgeseg] [--no-table3] [--ycb-dir ../shared/data/ycb]

A run folder that already holds results is resumed, and the wall time then covers only
the remainder (the script says so); use a fresh folder to time the whole.
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import argparse
import collections
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from nudgeseg.eval.cli_eval import build_blocks, build_settings  # noqa: E402
from nudgeseg.eval.report import write_report  # noqa: E402
from nudgeseg.eval.runner import RESULTS_NAME, ResultsFile, run_eval  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--trials", type=int, default=25)
    ap.add_argument("--methods", default=None, help="restrict --all to these methods")
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument("--max-nudges", type=int, default=None)
    ap.add_argument(
        "--no-table3", action="store_true", help="Tables I-II only (no flow-noise trials)"
    )
    ap.add_argument(
        "--ycb-dir",
        default=os.environ.get(
            "NUDGESEG_YCB_DIR", os.path.join(os.path.dirname(__file__), "../../shared/data/ycb")
        ),
    )
    ap.add_argument("--ray", default=None, help="Ray address (default: local worker processes)")
    args = ap.parse_args()
    ns = argparse.Namespace(
        all=True,
        sequence=None,
        methods=args.methods,
        noise="none",
        width=args.width,
        height=args.height,
        robot="arm",
        max_nudges=args.max_nudges,
        ycb_dir=args.ycb_dir,
    )
    settings = build_settings(ns)
    blocks = build_blocks(ns)
    if args.no_table3:
        blocks = tuple(b for b in blocks if all(n.key == "none" for n in b.noises))
    resumed = (Path(args.out) / RESULTS_NAME).is_file()
    print(
        f"nudgeseg eval --all: {args.trials} trials, {args.width}x{args.height}, "
        f"{args.workers} workers, {os.cpu_count()} CPUs, {platform.machine()}"
        + (" (resuming: the wall time covers only what is left)" if resumed else ""),
        flush=True,
    )
    t0 = time.perf_counter()
    try:
        summary = run_eval(
            args.out,
            blocks,
            trials=args.trials,
            settings=settings,
            workers=args.workers,
            ray_address=args.ray,
            argv=["benchmarks/bench_eval_all.py", *sys.argv[1:]],
        )
    except ValueError as exc:
        raise SystemExit(f"bench_eval_all: {exc}") from None
    wall = time.perf_counter() - t0
    t1 = time.perf_counter()
    rep = write_report(args.out)
    t_report = time.perf_counter() - t1

    rows = list(ResultsFile(Path(args.out) / RESULTS_NAME).latest().values())
    by_method: dict[str, float] = collections.defaultdict(float)
    n_method: dict[str, int] = collections.Counter()
    for r in rows:
        by_method[r["method"]] += float(r.get("seconds") or 0.0)
        n_method[r["method"]] += 1
    print(
        f"\nwall time: {wall / 60:.1f} min for {summary.written} trials "
        f"({summary.failed} failed, {summary.skipped_keys} already done); report {t_report:.1f} s"
    )
    print("seconds per method, summed over workers (passive: segmenting and scoring only):")
    for m, s in sorted(by_method.items(), key=lambda kv: -kv[1]):
        print(
            f"  {m:20s} {n_method[m]:4d} trials  {s / 60:7.1f} min  {s / n_method[m]:6.1f} s/trial"
        )
    table_ii = [r for r in rows if r["method"] == "nudgeseg" and r["noise"] == "none"]
    if table_ii:
        work = sum(float(r.get("seconds") or 0.0) for r in table_ii)
        per_trial = work / len(table_ii)
        print(
            f"NudgeSeg, Tables I-II only: {len(table_ii)} trials, {work / 60:.1f} min of work "
            f"({per_trial:.1f} s/trial); 4 x 25 trials would take about "
            f"{100 * per_trial / 60 / max(1, args.workers):.1f} min wall with {args.workers} "
            "workers (goal <= 45 min)"
        )
    md = rep.markdown.read_text()
    keep = [
        part
        for part in md.split("\n### ")
        if part.startswith(("Table I", "Table II", "Table III", "Unseen"))
    ]
    print("\n### " + "\n### ".join(keep))


if __name__ == "__main__":
    main()
