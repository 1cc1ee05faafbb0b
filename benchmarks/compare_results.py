"""Compare two evaluation runs' ``results.jsonl`` trial by trial.

A change that should not change results is checked by rerunning the same trials and
comparing: every (sequence, trial, method, noise) present in both runs must have the
same scores (IoU, DR, every per-object IoU, ...), the same number of nudges and the same
termination. Timings, memory, hosts and paths are ignored.

    python benchmarks/compare_results.py BEFORE_DIR AFTER_DIR

A folder may hold ``results.jsonl.gz`` instead (``docs/results`` keeps the README's run so).

Prints one line per differing result and a summary; exits 1 if any result differs or
the runs share no result.

A change that is meant to change results is judged the same way, on the same trials:

    python benchmarks/compare_results.py BEFORE_DIR AFTER_DIR --paired

prints, for every sequence, method and flow noise the two runs share, the mean of
(after - before) of IoU, DR_75 and nudges over the shared trials with its 95 % Student-t
interval (:func:`nudgeseg.eval.report.paired_difference`), and how many trials rose,
fell or stayed. Trials of one scene are much alike whichever code runs them, so this
interval is far narrower than the two runs' own intervals side by side.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from pathlib import Path
from typing import Any

#: Fields that vary from run to run without the method's output changing.
IGNORED = {"seconds", "host", "pid", "finished_at", "trial_dir", "traceback", "peak_rss_mib"}


def load(folder: Path) -> dict[tuple[Any, ...], dict[str, Any]]:
    """The ``ok`` results of a run folder keyed by (sequence, trial, method, noise)."""
    path, packed = folder / "results.jsonl", folder / "results.jsonl.gz"
    if path.is_file():
        text = path.read_text()
    elif packed.is_file():  # the README's run, kept in docs/results
        text = gzip.decompress(packed.read_bytes()).decode()
    else:
        raise SystemExit(f"no results.jsonl (or results.jsonl.gz) in {folder}")
    out: dict[tuple[Any, ...], dict[str, Any]] = {}
    for line in text.splitlines():
        if not line.strip():
            continue
        row = json.loads(line)
        key = (row["sequence"], row["trial"], row["method"], row["noise"])
        out[key] = {k: v for k, v in row.items() if k not in IGNORED}
    return out


def paired(
    a: dict[tuple[Any, ...], dict[str, Any]], b: dict[tuple[Any, ...], dict[str, Any]]
) -> int:
    """Print the paired differences ``b - a`` per (sequence, method, noise); 1 if none."""
    from nudgeseg.eval.report import paired_difference

    def by_group(run: dict[tuple[Any, ...], dict[str, Any]]) -> dict[tuple[Any, ...], dict]:
        groups: dict[tuple[Any, ...], dict] = {}
        for (seq, trial, method, noise), row in run.items():
            groups.setdefault((seq, method, noise), {})[trial] = row
        return groups

    ga, gb = by_group(a), by_group(b)
    shared = sorted(set(ga) & set(gb), key=str)
    for group in shared:
        cells, n = [], 0
        for field, scale, digits in (("iou", 1.0, 3), ("dr75", 100.0, 1), ("nudges", 1.0, 1)):
            before, after = (
                {t: float(r[field]) for t, r in g[group].items() if r.get(field) is not None}
                for g in (ga, gb)
            )
            st, up, down = paired_difference(after, before)
            n = st.n
            mean = sum(before[t] for t in after if t in before) / max(st.n, 1)
            cells.append(
                f"{field} {mean * scale:.{digits}f} "
                + st.format(scale=scale, digits=digits, signed=True)
                + (f" (up {up}, down {down})" if field == "iou" else "")
            )
        seq, method, noise = group
        print(f"{seq:14s} {method:20s} {noise:6s} n={n:3d}  " + "  ".join(cells))
    return 0 if shared else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument(
        "--paired",
        action="store_true",
        help="print paired differences (after - before) instead of checking identity",
    )
    args = p.parse_args(argv)
    a, b = load(args.before), load(args.after)
    if args.paired:
        return paired(a, b)
    shared = sorted(set(a) & set(b), key=str)
    differ = 0
    for key in shared:
        fields = sorted(k for k in set(a[key]) | set(b[key]) if a[key].get(k) != b[key].get(k))
        if fields:
            differ += 1
            shown = ", ".join(f"{f}: {a[key].get(f)!r} -> {b[key].get(f)!r}" for f in fields[:3])
            print(f"DIFFERS {key}: {shown}")
    only = len(set(a) ^ set(b))
    print(f"{len(shared)} results in both runs, {differ} differ, {only} in one run only")
    return 0 if shared and differ == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
