"""What each addition beyond the paper buys: NudgeSeg with that one addition switched off.

Runs (resumably) ``nudgeseg`` and every ``without-*`` method on the same evaluation
trials, then prints, per addition, the IoU of NudgeSeg without it minus NudgeSeg's IoU,
trial by trial (paired), as a mean with a 95 % t-interval, per sequence and over all
trials. A negative change means the addition helps.

    python benchmarks/bench_additions.py --out DIR --trials 10 --workers 2 \
        --ycb-dir ../shared/data/ycb [--sequences rocks,ycb] [--no-run] [--markdown]

``--no-run`` only reads ``DIR/results.jsonl`` (e.g. of an earlier run).
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import argparse
import json
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy import stats

SEQUENCES = ("grassmoss", "rocks", "ycb", "ycb-attached")


def _interval(values: list[float]) -> tuple[float, float]:
    """Mean and half-width of the 95 % t-interval (0 for fewer than two values)."""
    a = np.asarray(values, dtype=np.float64)
    if a.size < 2:
        return float(a.mean()) if a.size else float("nan"), 0.0
    half = float(stats.t.ppf(0.975, a.size - 1) * a.std(ddof=1) / np.sqrt(a.size))
    return float(a.mean()), half


def _load(out: Path) -> dict[tuple[str, int, str], float]:
    iou: dict[tuple[str, int, str], float] = {}
    for line in (out / "results.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row.get("status") == "ok" and row["noise"] == "none":
            iou[(row["sequence"], row["trial"], row["method"])] = float(row["iou"])
    return iou


def _table(iou: dict[tuple[str, int, str], float], sequences: list[str], markdown: bool) -> str:
    from nudgeseg.perception.loop import ADDITIONS

    head = ["addition", "section", *sequences, "all"]
    rows = [head]
    for name, addition in ADDITIONS.items():
        method = f"without-{name}"
        cells = [name, addition.section]
        every: list[float] = []
        for seq in sequences:
            diffs = [
                iou[(s, t, method)] - iou[(s, t, "nudgeseg")]
                for (s, t, m) in iou
                if s == seq and m == method and (s, t, "nudgeseg") in iou
            ]
            every += diffs
            mean, half = _interval(diffs)
            cells.append(f"{mean:+.3f} ± {half:.3f}" if diffs else "-")
        mean, half = _interval(every)
        cells.append(f"{mean:+.3f} ± {half:.3f}" if every else "-")
        rows.append(cells)
    base = defaultdict(list)
    for (s, _, m), v in iou.items():
        if m in ("nudgeseg", "paper"):
            base[(s, m)].append(v)
    for m in ("nudgeseg", "paper"):
        if not any(k[1] == m for k in base):
            continue
        cells = [f"({m} IoU)", ""]
        for seq in sequences:
            vals = base.get((seq, m), [])
            cells.append(f"{np.mean(vals):.3f} (n={len(vals)})" if vals else "-")
        vals = [v for seq in sequences for v in base.get((seq, m), [])]
        cells.append(f"{np.mean(vals):.3f}" if vals else "-")
        rows.append(cells)
    if markdown:
        lines = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
        lines += ["| " + " | ".join(r) + " |" for r in rows[1:]]
        return "\n".join(lines)
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=Path, help="run folder (resumable)")
    p.add_argument("--trials", type=int, default=10, help="evaluation trials per sequence")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--ycb-dir", default=None)
    p.add_argument("--sequences", default=",".join(SEQUENCES))
    p.add_argument("--no-run", action="store_true", help="only print the table of DIR")
    p.add_argument("--markdown", action="store_true", help="print a Markdown table")
    args = p.parse_args(argv)
    sequences = [s.strip() for s in args.sequences.split(",") if s.strip()]
    if not args.no_run:
        cmd = [
            sys.executable,
            "-m",
            "nudgeseg.cli",
            "eval",
            "--sequence",
            ",".join(sequences),
            "--trials",
            str(args.trials),
            "--methods",
            "nudgeseg,additions",
            "--workers",
            str(args.workers),
            "--out",
            str(args.out),
            "--no-report",
        ]
        if args.ycb_dir:
            cmd += ["--ycb-dir", args.ycb_dir]
        t0 = time.perf_counter()
        done = subprocess.run(cmd, check=False)
        if done.returncode != 0:
            return done.returncode
        print(f"eval: {time.perf_counter() - t0:.0f} s wall", file=sys.stderr)
    print(_table(_load(args.out), sequences, args.markdown))
    return 0


if __name__ == "__main__":
    sys.exit(main())
