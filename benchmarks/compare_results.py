"""Compare two evaluation runs' ``results.jsonl`` trial by trial.

A change that should not change results is checked by rerunning the same trials and
comparing: every (sequence, trial, method, noise) present in both runs must have the
same scores (IoU, DR, every per-object IoU, ...), the same number of nudges and the same
termination. Timings, memory, hosts and paths are ignored.

    python benchmarks/compare_results.py BEFORE_DIR AFTER_DIR

A folder may hold ``results.jsonl.gz`` instead (``docs/results`` keeps the README's run so).

Prints one line per differing result and a summary; exits 1 if any result differs or
the runs share no result.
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    args = p.parse_args(argv)
    a, b = load(args.before), load(args.after)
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
