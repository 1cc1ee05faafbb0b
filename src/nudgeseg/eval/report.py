"""The report of a run folder: the paper's Tables I-III with our numbers beside the paper's.

:func:`write_report` reads ``DIR/results.jsonl`` (the newest line of every key) and
writes

- ``report.md``: Table I (sequences, N, N_avg), Table II (a)-(d) (IoU, DR_50, DR_75,
  IoU_s) in the paper's layout, the ablations, every method paired against NudgeSeg on
  the same trials (:func:`table_paired`), Table III (flow noise), the UOIS measures
  (overlap / boundary P, R, F and %75, as OCID / OSD evaluations report them), timings,
  failures, and the failure anatomy of active methods (:mod:`nudgeseg.eval.anatomy`: the
  share of objects in each class and of nudges in each outcome; left out when no result
  line carries an ``anatomy`` field);
- ``plots/``: bar charts per metric (sequences x methods, with the confidence
  intervals and the paper's NudgeSeg figure as a tick) and noise curves;
- ``report.html``: the same tables and plots, and a gallery of trials, worst first
  (failures, then increasing IoU): first frame, final masks beside ground truth, the
  animation, and each active trial's object classes and nudge outcomes.

Statistics
----------
Every trial is one sample. A cell shows the mean over the trials that succeeded and,
with ``n >= 2``, the half-width of the 95 % Student-t confidence interval of that mean,
``t_{0.975, n-1} * s / sqrt(n)`` with ``s`` the sample standard deviation (ddof 1).
``IoU_s`` is undefined on a trial where no object reached IoU 0.5; such trials are left
out of its mean (its ``n`` says how many remain). DR values are shown in percent, as in
the paper. Failed trials are left out of the means and counted in Table I's last column.

The paper's numbers (:data:`PAPER_TABLE_I`, :data:`PAPER_TABLE_II`,
:data:`PAPER_TABLE_III`) are typed from the paper's LaTeX tables and are always marked
"paper". Our passive baselines are not the paper's Mask R-CNN / PointRend (COCO weights
are not available here); the tables print both, each under its own name.
"""

from __future__ import annotations

import html
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nudgeseg.eval.anatomy import GLUED_KIND, NUDGE_OUTCOMES, OBJECT_CLASSES, object_kind
from nudgeseg.eval.methods import METHODS, TABLE_II_METHODS, TABLE_III_NOISE, NoiseSetting
from nudgeseg.eval.runner import RESULTS_NAME, ResultsFile
from nudgeseg.eval.sequences import SEQUENCES, TABLE_SEQUENCES

__all__ = [
    "PAPER_TABLE_I",
    "PAPER_TABLE_II",
    "PAPER_TABLE_II_COLUMNS",
    "PAPER_TABLE_III",
    "Stat",
    "ReportFiles",
    "mean_ci",
    "write_report",
]

# ----------------------------------------------------------------- the paper's numbers

#: Paper, Table I: object count range N and mean number of nudges N_avg per sequence.
PAPER_TABLE_I: dict[str, dict[str, Any]] = {
    "grassmoss": {"N": "5-8", "N_avg": 5.7},
    "rocks": {"N": "5-7", "N_avg": 5.2},
    "ycb": {"N": "5-9", "N_avg": 6.3},
    "ycb-attached": {"N": "4-8", "N_avg": 4.8},
}

#: Paper, Table II: its columns (method and sensor).
PAPER_TABLE_II_COLUMNS: tuple[str, ...] = (
    "NudgeSeg (mono)",
    "0-MMS (event)",
    "PointRend (color)",
    "PointRend (mono)",
    "Mask-RCNN (color)",
    "Mask-RCNN (mono)",
)

#: Paper, Table II (a)-(d), per metric and sequence, in PAPER_TABLE_II_COLUMNS order.
#: IoU and IoU_s as fractions, DR_50 and DR_75 in percent, as printed.
PAPER_TABLE_II: dict[str, dict[str, tuple[float, ...]]] = {
    "iou": {
        "grassmoss": (0.82, 0.77, 0.14, 0.14, 0.12, 0.10),
        "rocks": (0.87, 0.63, 0.16, 0.17, 0.11, 0.13),
        "ycb": (0.68, 0.58, 0.44, 0.42, 0.36, 0.39),
        "ycb-attached": (0.70, 0.61, 0.38, 0.35, 0.32, 0.32),
    },
    "dr50": {
        "grassmoss": (89.6, 64.3, 11.1, 9.4, 8.2, 6.7),
        "rocks": (94.1, 30.2, 14.7, 14.1, 9.5, 7.7),
        "ycb": (80.9, 28.4, 42.4, 40.6, 36.1, 39.3),
        "ycb-attached": (82.0, 32.2, 37.7, 31.4, 32.1, 34.9),
    },
    "dr75": {
        "grassmoss": (86.3, 64.4, 10.1, 9.9, 7.4, 6.3),
        "rocks": (91.1, 30.9, 13.5, 13.2, 7.2, 6.1),
        "ycb": (74.5, 42.3, 38.8, 35.1, 32.9, 34.2),
        "ycb-attached": (76.2, 32.4, 33.1, 27.0, 27.2, 29.3),
    },
    "iou_s": {
        "grassmoss": (0.88, 0.84, 0.83, 0.80, 0.81, 0.79),
        "rocks": (0.89, 0.80, 0.97, 0.95, 0.91, 0.88),
        "ycb": (0.77, 0.70, 0.96, 0.88, 0.92, 0.85),
        "ycb-attached": (0.75, 0.72, 0.79, 0.77, 0.75, 0.72),
    },
}
#: Paper, Table II (d), the values in parentheses: GrassMoss IoU_s of the passive
#: methods after removing the adversarial (glued) examples.
PAPER_TABLE_II_IOU_S_NO_GLUED: dict[str, tuple[float | None, ...]] = {
    "grassmoss": (None, None, 0.91, 0.87, 0.90, 0.88),
}

#: Paper, Table III (GrassMoss, NudgeSeg with PWC-Net flow): columns are noise keys.
PAPER_TABLE_III: dict[str, dict[str, float]] = {
    "iou": {
        "none": 0.82,
        "M5": 0.77,
        "M10": 0.70,
        "M20": 0.64,
        "A10": 0.62,
        "A20": 0.41,
        "A30": 0.23,
    },
    "dr50": {"none": 89, "M5": 82, "M10": 74, "M20": 68, "A10": 61, "A20": 60, "A30": 49},
    "dr75": {"none": 86, "M5": 77, "M10": 69, "M20": 60, "A10": 46, "A20": 37, "A30": 17},
}

METRIC_TITLES = {
    "iou": "IoU ↑",
    "dr50": "DR_50 (%) ↑",
    "dr75": "DR_75 (%) ↑",
    "iou_s": "IoU_s ↑ (for DR_50)",
}
PERCENT_METRICS = ("dr50", "dr75")
UOIS_FIELDS = (
    ("overlap_precision", "Overlap P"),
    ("overlap_recall", "Overlap R"),
    ("overlap_f", "Overlap F"),
    ("boundary_precision", "Boundary P"),
    ("boundary_recall", "Boundary R"),
    ("boundary_f", "Boundary F"),
    ("overlap_f75", "%75"),
)

# ----------------------------------------------------------------------- statistics


@dataclass(frozen=True)
class Stat:
    """Mean of per-trial values with the half-width of its 95 % t confidence interval."""

    n: int  # trials with a defined value
    mean: float  # NaN when n == 0
    ci: float  # half-width of the 95 % CI; NaN when n < 2

    def format(self, *, scale: float = 1.0, digits: int = 2, signed: bool = False) -> str:
        """``"0.82 ± 0.03"``, ``"0.82"`` (n = 1) or ``"–"`` (n = 0); with ``signed`` the
        mean carries its sign (``"+0.012 ± 0.020"``, for differences)."""
        if self.n == 0 or math.isnan(self.mean):
            return "–"
        m = f"{self.mean * scale:{'+' if signed else ''}.{digits}f}"
        if self.n < 2 or math.isnan(self.ci):
            return m
        return f"{m} ± {self.ci * scale:.{digits}f}"


def mean_ci(values: Iterable[float | None], *, level: float = 0.95) -> Stat:
    """Mean and Student-t confidence half-width ``t_{(1+level)/2, n-1} * s / sqrt(n)``.

    ``None`` and NaN values are left out.
    """
    from scipy import stats

    v = np.array([x for x in values if x is not None and not math.isnan(float(x))], dtype=float)
    n = int(v.size)
    if n == 0:
        return Stat(0, math.nan, math.nan)
    mean = float(v.mean())
    if n < 2:
        return Stat(n, mean, math.nan)
    s = float(v.std(ddof=1))
    half = float(stats.t.ppf(0.5 + level / 2.0, n - 1)) * s / math.sqrt(n)
    return Stat(n, mean, half)


# -------------------------------------------------------------------------- tables


@dataclass
class Table:
    """A table rendered to both Markdown and HTML."""

    title: str
    header: list[str]
    rows: list[list[str]]
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        """GitHub-flavoured Markdown."""
        lines = [f"### {self.title}", ""]
        lines.append("| " + " | ".join(self.header) + " |")
        lines.append("|" + "|".join(["---"] * len(self.header)) + "|")
        for r in self.rows:
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in r) + " |")
        lines.append("")
        for n in self.notes:
            lines.append(f"_{n}_")
            lines.append("")
        return "\n".join(lines)

    def html(self) -> str:
        """An HTML ``<table>`` with its title and notes."""
        e = html.escape
        parts = [f"<h3>{e(self.title)}</h3>", "<table>", "<tr>"]
        parts += [f"<th>{e(h)}</th>" for h in self.header]
        parts.append("</tr>")
        for r in self.rows:
            parts.append("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>")
        parts.append("</table>")
        parts += [f"<p class='note'>{e(n)}</p>" for n in self.notes]
        return "\n".join(parts)


class _Results:
    """The newest result line of every key, indexed for the tables."""

    def __init__(self, rows: list[dict[str, Any]]) -> None:
        self.rows = rows
        self.ok = [r for r in rows if r.get("status") == "ok"]
        self.failed = [r for r in rows if r.get("status") != "ok"]
        seqs = {r["sequence"] for r in rows}
        self.sequences = [s for s in TABLE_SEQUENCES if s in seqs] + sorted(
            seqs - set(TABLE_SEQUENCES)
        )
        present = {r["method"] for r in rows}
        self.methods = [m for m in METHODS if m in present] + sorted(present - set(METHODS))

    def values(self, seq: str, method: str, noise: str, metric: str) -> list[float | None]:
        out: list[float | None] = []
        for r in self.ok:
            if r["sequence"] == seq and r["method"] == method and r["noise"] == noise:
                v = r.get(metric)
                if v is None and metric in (r.get("metrics") or {}):
                    v = r["metrics"][metric]
                out.append(None if v is None else float(v))
        return out

    def stat(self, seq: str, method: str, noise: str, metric: str) -> Stat:
        return mean_ci(self.values(seq, method, noise, metric))

    def has(self, seq: str, method: str, noise: str = "none") -> bool:
        return any(
            r["sequence"] == seq and r["method"] == method and r["noise"] == noise
            for r in self.rows
        )

    def count(self, seq: str, method: str, noise: str, *, failed: bool) -> int:
        src = self.failed if failed else self.ok
        return sum(
            r["sequence"] == seq and r["method"] == method and r["noise"] == noise for r in src
        )


def _paper_seq_name(seq: str) -> str:
    return SEQUENCES[seq].paper_name if seq in SEQUENCES else seq


def _fmt_paper(v: float | None, digits: int) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def table_i(res: _Results) -> Table:
    """Table I: sequences, N, N_avg (ours beside the paper's).

    N_avg of the ``paper`` method (NudgeSeg as printed) stands beside nudgeseg's when the
    run has it.
    """
    with_paper = "paper" in res.methods
    rows = []
    for s in res.sequences:
        spec = SEQUENCES.get(s)
        n_range = f"{spec.count_range[0]}-{spec.count_range[1]}" if spec else "?"
        paper = PAPER_TABLE_I.get(s, {})
        counts = res.stat(s, "nudgeseg", "none", "count")
        navg = res.stat(s, "nudgeseg", "none", "nudges")
        ok = res.count(s, "nudgeseg", "none", failed=False)
        bad = res.count(s, "nudgeseg", "none", failed=True)
        navg_cells = [navg.format(digits=1)]
        if with_paper:
            navg_cells.append(res.stat(s, "paper", "none", "nudges").format(digits=1))
        rows.append(
            [
                _paper_seq_name(s),
                n_range,
                str(paper.get("N", "–")),
                counts.format(digits=1),
                *navg_cells,
                _fmt_paper(paper.get("N_avg"), 1),
                f"{ok}" + (f" ({bad} failed)" if bad else ""),
            ]
        )
    notes = [
        "N_avg: mean number of nudges per trial of nudgeseg (mean ± 95 % CI over trials); "
        "N_i: objects placed in a trial.",
    ]
    if with_paper:
        notes.append("N_avg paper method: the same for the paper method (NudgeSeg as printed).")
    return Table(
        "Table I: evaluation sequences",
        [
            "Sequence",
            "N (ours)",
            "N (paper)",
            "mean N_i (ours)",
            "N_avg NudgeSeg (ours)",
            *(["N_avg paper method (ours)"] if with_paper else []),
            "N_avg (paper)",
            "trials (ours)",
        ],
        rows,
        notes,
    )


def _table_ii_columns(res: _Results) -> list[tuple[str, str, int | None]]:
    """Columns of Table II: ``(header, our method or "", paper column index or None)``.

    Each of our methods stands right before the paper's column it stands in for:
    nudgeseg, paper | NudgeSeg (paper), single-large-nudge | 0-MMS (paper), then our
    passive baselines | the paper's PointRend and Mask R-CNN columns.
    """
    cols: list[tuple[str, str, int | None]] = []
    present = [m for m in TABLE_II_METHODS if m in res.methods]
    for ours, paper_index in ((("nudgeseg", "paper"), 0), (("single-large-nudge",), 1)):
        for m in ours:
            if m in present:
                cols.append((f"{m} (ours)", m, None))
        cols.append((f"paper: {PAPER_TABLE_II_COLUMNS[paper_index]}", "", paper_index))
    for m in present:
        if METHODS[m].kind == "passive":
            cols.append((f"{m} (ours)", m, None))
    for i in range(2, len(PAPER_TABLE_II_COLUMNS)):
        cols.append((f"paper: {PAPER_TABLE_II_COLUMNS[i]}", "", i))
    return cols


def table_ii(res: _Results) -> list[Table]:
    """Table II (a)-(d): our Table II methods, each beside the paper's column it stands for."""
    cols = _table_ii_columns(res)
    out = []
    for letter, metric in zip("abcd", ("iou", "dr50", "dr75", "iou_s"), strict=True):
        scale = 100.0 if metric in PERCENT_METRICS else 1.0
        digits = 1 if metric in PERCENT_METRICS else 2
        rows = []
        for s in res.sequences:
            row = [_paper_seq_name(s)]
            paper = PAPER_TABLE_II[metric].get(s)
            extra = PAPER_TABLE_II_IOU_S_NO_GLUED.get(s) if metric == "iou_s" else None
            for _, method, i in cols:
                if i is None:
                    row.append(
                        res.stat(s, method, "none", metric).format(scale=scale, digits=digits)
                    )
                    continue
                cell = _fmt_paper(paper[i], digits) if paper else "–"
                if extra and extra[i] is not None:
                    cell += f" ({extra[i]:.2f})"
                row.append(cell)
            rows.append(row)
        notes = []
        if letter == "a":
            notes.append(
                "paper is our NudgeSeg as printed (every addition beyond the paper off); "
                "single-large-nudge is our NudgeSeg ablation in the regime the paper gives 0-MMS "
                "(one large nudge); passive-fh / passive-ws are scikit-image segmenters standing "
                "where Mask R-CNN / PointRend stood (no COCO weights here), scored at their best "
                "time index on monochrome frames. 'paper:' columns are the paper's own figures."
            )
        if metric == "iou_s":
            notes.append(
                "Paper: (·) is IoU_s after removing the adversarial (glued) examples in "
                "GrassMoss. Ours: mean over trials where some object reached IoU 0.5."
            )
        header = ["Sequence"] + [h for h, _, _ in cols]
        out.append(Table(f"Table II ({letter}): {METRIC_TITLES[metric]}", header, rows, notes))
    return out


def table_methods(res: _Results) -> Table:
    """Every method (ablations included) on every sequence, all four metrics and N."""
    rows = []
    for s in res.sequences:
        for m in res.methods:
            if not res.has(s, m):
                continue
            rows.append(
                [
                    _paper_seq_name(s),
                    m,
                    res.stat(s, m, "none", "iou").format(),
                    res.stat(s, m, "none", "dr50").format(scale=100, digits=1),
                    res.stat(s, m, "none", "dr75").format(scale=100, digits=1),
                    res.stat(s, m, "none", "iou_s").format(),
                    res.stat(s, m, "none", "nudges").format(digits=1),
                    str(res.count(s, m, "none", failed=False)),
                    str(res.count(s, m, "none", failed=True)),
                ]
            )
    return Table(
        "All methods and ablations (ours, no flow noise)",
        ["Sequence", "Method", "IoU", "DR_50 %", "DR_75 %", "IoU_s", "nudges", "trials", "failed"],
        rows,
        [
            "Passive methods' nudges: nudges before the frame kept (best time index). "
            + "; ".join(f"{m}: {METHODS[m].description}" for m in res.methods if m in METHODS)
        ],
    )


#: The method every other method is paired against in :func:`table_paired`.
PAIRED_REFERENCE = "nudgeseg"
#: The metrics of :func:`table_paired`: result field, column title, scale, digits.
_PAIRED_METRICS = (
    ("iou", "IoU", 1.0, 3),
    ("dr75", "DR_75 (points)", 100.0, 1),
    ("nudges", "nudges", 1.0, 1),
)


def _trial_values(res: _Results, seq: str, method: str, metric: str) -> dict[int, float]:
    """``{trial: value}`` of one method's successful, noise-free trials of a sequence."""
    out: dict[int, float] = {}
    for r in res.ok:
        if r["sequence"] == seq and r["method"] == method and r["noise"] == "none":
            v = r.get(metric)
            if v is not None and not math.isnan(float(v)):
                out[int(r["trial"])] = float(v)
    return out


def paired_difference(a: dict[int, float], b: dict[int, float]) -> tuple[Stat, int, int]:
    """The mean of ``a[t] - b[t]`` over the trials ``t`` both have, with its 95 % t
    interval, and how many of those trials ``a`` is above and below ``b``."""
    common = sorted(set(a) & set(b))
    d = [a[t] - b[t] for t in common]
    return mean_ci(d), sum(x > 0 for x in d), sum(x < 0 for x in d)


def table_paired(res: _Results, reference: str = PAIRED_REFERENCE) -> Table | None:
    """Every other method minus ``reference``, trial by trial on the same scenes.

    Every method of a sequence runs on the same scenes (the same seeds), so the
    difference of two methods on each scene takes out how hard the scene is, which is
    most of the spread between trials: a paired interval is much narrower than the two
    methods' own intervals side by side, and says whether a difference is more than
    chance. ``None`` when no sequence has the reference and another method.
    """
    rows = []
    for s in res.sequences:
        if not res.has(s, reference):
            continue
        ref = {m: _trial_values(res, s, reference, m) for m, _, _, _ in _PAIRED_METRICS}
        for m in res.methods:
            if m == reference or not res.has(s, m):
                continue
            cells, n = [], 0
            for metric, _, scale, digits in _PAIRED_METRICS:
                other = _trial_values(res, s, m, metric)
                stat, above, below = paired_difference(other, ref[metric])
                n = max(n, stat.n)
                cell = stat.format(scale=scale, digits=digits, signed=True)
                if metric == "iou":
                    cell += f" ({above} / {below})"
                cells.append(cell)
            rows.append([_paper_seq_name(s), m, *cells, str(n)])
    if not rows:
        return None
    return Table(
        f"Paired against {reference}: method minus {reference} on the same trials",
        ["Sequence", "Method"]
        + [t + (" (above / below)" if k == "iou" else "") for k, t, _, _ in _PAIRED_METRICS]
        + ["trials"],
        rows,
        [
            f"Mean over the trials both methods finished of (method - {reference}) on the "
            "same scene, ± the half-width of its 95 % Student-t interval; an interval "
            f"that excludes 0 is a difference beyond chance. In brackets: trials where "
            f"the method's IoU is above / below {reference}'s. Passive methods' nudges "
            "are those before the frame they kept.",
        ],
    )


def _noise_columns(res: _Results, seq: str) -> list[str]:
    present = {r["noise"] for r in res.rows if r["sequence"] == seq}
    order = [n.key for n in TABLE_III_NOISE]
    return [k for k in order if k in present or k == "none"] + sorted(present - set(order))


def _noise_title(key: str) -> str:
    n = NoiseSetting.parse(key)
    parts = []
    if n.eps_magnitude_pct:
        parts.append(f"ε_M={n.eps_magnitude_pct:g}%")
    if n.eps_angle_deg:
        parts.append(f"ε_A={n.eps_angle_deg:g}°")
    return ", ".join(parts) or "No Error"


def noise_sequences(res: _Results) -> list[str]:
    """Sequences with flow-noise results."""
    return [
        s
        for s in res.sequences
        if any(r["sequence"] == s and r["noise"] != "none" for r in res.rows)
    ]


def table_iii(res: _Results, seq: str) -> Table:
    """Table III: one sequence under flow noise, DIS and oracle flow beside the paper's."""
    cols = _noise_columns(res, seq)
    rows = []
    for metric in ("iou", "dr50", "dr75"):
        scale = 100.0 if metric in PERCENT_METRICS else 1.0
        digits = 0 if metric in PERCENT_METRICS else 2
        for method, label in (
            ("nudgeseg", "DIS flow (ours)"),
            ("oracle-flow", "oracle flow (ours)"),
        ):
            if not any(res.has(seq, method, c) for c in cols):
                continue
            rows.append(
                [METRIC_TITLES[metric], label]
                + [
                    res.stat(seq, method, c, metric).format(scale=scale, digits=digits)
                    for c in cols
                ]
            )
        if seq == "grassmoss":
            paper = PAPER_TABLE_III[metric]
            rows.append(
                [METRIC_TITLES[metric], "PWC-Net flow (paper)"]
                + [_fmt_paper(paper.get(c), digits) for c in cols]
            )
    return Table(
        f"Table III: {_paper_seq_name(seq)} with errors in flow angle A and magnitude M",
        ["Err. metric", "flow"] + [_noise_title(c) for c in cols],
        rows,
        [
            "Noise injected per pixel as Eqs. (10)-(11): magnitude times (1 + U(ε_M)/100), "
            "angle plus U(ε_A) (additive; see nudgeseg.perception.noise). Paper: noise added "
            "to PWC-Net's flow."
        ],
    )


def table_uois(res: _Results) -> Table:
    """The UOIS measures (OCID / OSD protocol) of every method, in percent."""
    rows = []
    for s in res.sequences:
        for m in res.methods:
            if not res.has(s, m):
                continue
            rows.append(
                [_paper_seq_name(s), m]
                + [res.stat(s, m, "none", f).format(scale=100, digits=1) for f, _ in UOIS_FIELDS]
            )
    return Table(
        "Unseen-object segmentation measures (UOIS / OCID / OSD protocol, %)",
        ["Sequence", "Method"] + [t for _, t in UOIS_FIELDS],
        rows,
        [
            "Overlap and boundary precision / recall / F-measure after Hungarian matching by "
            "overlap F, and %75 = objects matched with F >= 75 % (nudgeseg.eval.metrics)."
        ],
    )


def table_timing(res: _Results) -> Table:
    """Seconds per trial and in total, per method."""
    rows = []
    for m in res.methods:
        secs = [
            float(r["seconds"])
            for r in res.rows
            if r["method"] == m and r.get("seconds") is not None
        ]
        st = mean_ci(secs)
        rss = [
            float(r["peak_rss_mib"])
            for r in res.rows
            if r["method"] == m and r.get("peak_rss_mib") is not None
        ]
        peak = f"{max(rss):.0f}" if rss else "-"
        rows.append([m, str(len(secs)), st.format(digits=1), f"{sum(secs) / 60:.1f}", peak])
    return Table(
        "Time per trial",
        [
            "Method",
            "trials",
            "seconds per trial",
            "total minutes (summed over workers)",
            "peak worker memory, MiB",
        ],
        rows,
        [
            "Passive methods: time to segment and score the frames, not the interaction.",
            "Peak worker memory: the largest resident memory a worker process had reached "
            "when it finished one of the method's trials.",
        ],
    )


def table_failures(res: _Results) -> Table | None:
    """Failed trials with their error, if any."""
    if not res.failed:
        return None
    rows = [
        [r["sequence"], str(r["trial"]), r["method"], r["noise"], str(r.get("error", ""))[:160]]
        for r in res.failed
    ]
    return Table(
        f"Failed trials ({len(rows)})", ["Sequence", "trial", "method", "noise", "error"], rows
    )


# ------------------------------------------------------------------ failure anatomy


def _noise_order(key: str) -> tuple[int, str]:
    """Rows of one method: no noise first, then Table III's noise settings in its order,
    then any other setting by name (a set's order would change from run to run)."""
    table = [n.key for n in TABLE_III_NOISE]
    return (table.index(key), "") if key in table else (len(table), key)


def _anatomy_table(res: _Results, part: str, keys: Sequence[str], title: str) -> Table | None:
    """Per sequence, method and noise: the share of ``part`` ("objects" or "nudges") in
    each of ``keys``, pooled over the trials whose result line has an anatomy."""
    groups: dict[tuple[str, str, str], list[dict[str, int]]] = {}
    for r in res.ok:
        counts = (r.get("anatomy") or {}).get(part)
        if isinstance(counts, dict):
            groups.setdefault((r["sequence"], r["method"], r["noise"]), []).append(counts)
    if not groups:
        return None
    rows = []
    for s in res.sequences:
        for m in res.methods:
            for n in sorted({k[2] for k in groups if k[:2] == (s, m)}, key=_noise_order):
                trials = groups[(s, m, n)]
                total = sum(int(c.get(k, 0)) for c in trials for k in keys)
                cells = [
                    f"{100.0 * sum(int(c.get(k, 0)) for c in trials) / total:.1f}" if total else "–"
                    for k in keys
                ]
                name = m if n == "none" else f"{m} (noise {n})"
                rows.append([_paper_seq_name(s), name, str(len(trials)), str(total), *cells])
    return Table(title, ["Sequence", "Method", "trials", part, *keys], rows)


def table_anatomy_by_object(res: _Results) -> Table | None:
    """Per sequence, method and kind of object (:func:`~nudgeseg.eval.anatomy.object_kind`),
    without flow noise: how many objects of that kind the trials held, their mean IoU and
    the share of them in each class. Only sequences with more than one kind."""
    groups: dict[tuple[str, str], dict[str, list[dict[str, Any]]]] = {}
    for r in res.ok:
        per = (r.get("anatomy") or {}).get("per_object")
        if r.get("noise", "none") != "none" or not isinstance(per, list):
            continue
        kinds = groups.setdefault((r["sequence"], r["method"]), {})
        for o in per:
            kinds.setdefault(object_kind(str(o.get("name") or "")), []).append(o)
    rows = []
    for s in res.sequences:
        names = {k for (seq, _), kinds in groups.items() if seq == s for k in kinds}
        if len(names) < 2:
            continue
        for m in res.methods:
            pooled = groups.get((s, m))
            if not pooled:
                continue
            for kind in sorted(pooled, key=lambda k: (k == GLUED_KIND, k)):
                objs = pooled[kind]
                seen = [float(o.get("iou") or 0.0) for o in objs if o.get("why") != "not_visible"]
                iou = f"{sum(seen) / len(seen):.2f}" if seen else "–"
                cells = [
                    f"{100.0 * sum(o.get('class') == c for o in objs) / len(objs):.0f}"
                    for c in OBJECT_CLASSES
                ]
                rows.append([_paper_seq_name(s), m, kind or "–", str(len(objs)), iou, *cells])
    if not rows:
        return None
    table = Table(
        "Failure anatomy by object: ground-truth objects of each kind by class (%)",
        ["Sequence", "Method", "object", "objects", "IoU", *OBJECT_CLASSES],
        rows,
    )
    table.notes.append(
        "Objects pooled over the trials by kind: a scanned object by its folder name, the "
        "procedural ones by their stem, glued groups together. IoU: the mean of each object's "
        "IoU with its matched segment (0 if none), over the objects visible at the end, as "
        "the metrics count them. Runs "
        "without flow noise; sequences with a single kind are left out."
    )
    return table


ANATOMY_INTRO = (
    "Why active methods fail, from the simulator's ground truth: the share of ground-truth "
    "objects in each class and of nudges in each outcome (rows sum to 100 %). Result lines "
    "without an anatomy (older runs, passive methods) are left out."
)


def tables_anatomy(res: _Results) -> list[Table]:
    """The failure anatomy: % of objects per class and % of nudges per outcome."""
    objects = _anatomy_table(
        res, "objects", OBJECT_CLASSES, "Failure anatomy: ground-truth objects by class (%)"
    )
    nudges = _anatomy_table(res, "nudges", NUDGE_OUTCOMES, "Failure anatomy: nudges by outcome (%)")
    if objects is not None:
        objects.notes.append(
            "Every object of the scene (glued groups as one) gets the first class that holds: "
            "not visible at the end -> toppled_or_lost; IoU >= 0.75 well; >= 0.5 partly; never "
            "moved (< 3 mm, < 5°) -> never_moved_in_pile / _outside_pile (pile hull of the active "
            "step); its best-overlapping segment covers >= 30 % of it and of another object -> "
            "merged; that segment covers >= 10 % of it with precision or recall >= 0.5 -> partial; "
            "tilted > 30°, travelled > 30 mm or under 25 % still visible -> toppled_or_lost; "
            "otherwise moved_not_segmented (nudgeseg.eval.anatomy). Pooled over trials."
        )
    if nudges is not None:
        nudges.notes.append(
            "First outcome that holds: no contact reported; nothing moved (>= 3 mm or 5°) "
            "between the frames before and after; no motion cluster; every moved object "
            "already had IoU >= 0.75 in the hypothesis before the nudge (moved_only_finished); "
            "otherwise moved_something_new. Pooled over trials."
        )
    by_object = table_anatomy_by_object(res)
    return [t for t in (objects, nudges, by_object) if t is not None]


def _anatomy_lines(r: dict[str, Any]) -> list[str]:
    """The gallery's lines of one trial's anatomy; none when the line has none."""
    a = r.get("anatomy")
    if not isinstance(a, dict):
        return []

    def counts(part: str) -> str:
        c = a.get(part) or {}
        return " · ".join(f"{k} {v}" for k, v in c.items() if v) or "–"

    def one(o: dict[str, Any]) -> str:
        # IoU rounded down, so that an object just under a class bound does not show it.
        iou = math.floor(float(o.get("iou") or 0.0) * 100.0) / 100.0
        why = f", {o['why']}" if o.get("why") else ""
        return f"{o.get('label')} {o.get('name') or ''}: {o.get('class')} (IoU {iou:.2f}{why})"

    per = [one(o) for o in a.get("per_object") or []]
    return [
        f"objects: {counts('objects')}",
        f"nudges: {counts('nudges')}",
        "per object: " + (" · ".join(per) or "–"),
    ]


# --------------------------------------------------------------------------- plots


def _plots(res: _Results, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    methods = [m for m in res.methods if any(res.has(s, m) for s in res.sequences)]
    if methods and res.sequences:
        for metric in ("iou", "dr50", "dr75", "iou_s", "nudges"):
            scale = 100.0 if metric in PERCENT_METRICS else 1.0
            fig, ax = plt.subplots(figsize=(max(7.5, 1.6 * len(res.sequences) + 3.5), 4.0))
            width = 0.8 / max(1, len(methods))
            x = np.arange(len(res.sequences))
            for i, m in enumerate(methods):
                st = [res.stat(s, m, "none", metric) for s in res.sequences]
                means = [0.0 if math.isnan(v.mean) else v.mean * scale for v in st]
                errs = [0.0 if math.isnan(v.ci) else v.ci * scale for v in st]
                ax.bar(
                    x + (i - (len(methods) - 1) / 2) * width,
                    means,
                    width,
                    yerr=errs,
                    capsize=2,
                    label=m,
                )
            paper_key = metric if metric in PAPER_TABLE_II else None
            labelled = False
            for j, s in enumerate(res.sequences):
                if metric == "nudges" and s in PAPER_TABLE_I:
                    pv: float | None = PAPER_TABLE_I[s]["N_avg"]
                elif paper_key and s in PAPER_TABLE_II[paper_key]:
                    pv = PAPER_TABLE_II[paper_key][s][0]
                else:
                    pv = None
                if pv is not None:
                    ax.hlines(
                        pv,
                        j - 0.45,
                        j + 0.45,
                        colors="k",
                        linestyles="--",
                        linewidth=1.2,
                        label="_nolegend_" if labelled else "NudgeSeg (paper)",
                    )
                    labelled = True
            if metric != "nudges":
                # CIs of a few trials reach past the metric's range; the range is the point.
                ax.set_ylim(0.0, 1.05 * scale)
            ax.set_xticks(x, [_paper_seq_name(s) for s in res.sequences])
            ax.set_ylabel(METRIC_TITLES.get(metric, "nudges per trial (N_avg)"))
            ax.set_title(f"{METRIC_TITLES.get(metric, 'nudges')}: mean ± 95 % CI over trials")
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
            fig.tight_layout()
            path = out / f"bars_{metric}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            written.append(path)
    for seq in noise_sequences(res):
        fig, axes = plt.subplots(1, 2, figsize=(11.5, 4), sharey=True)
        for ax, kind, xs in (
            (axes[0], "M", (0, 5, 10, 20)),
            (axes[1], "A", (0, 10, 20, 30)),
        ):
            keys = ["none"] + [f"{kind}{v}" for v in xs[1:]]
            for metric, colour in (("iou", "C0"), ("dr50", "C1"), ("dr75", "C2")):
                for method, style in (("nudgeseg", "-o"), ("oracle-flow", "-s")):
                    st = [res.stat(seq, method, k, metric) for k in keys]
                    if all(v.n == 0 for v in st):
                        continue
                    ax.errorbar(
                        xs,
                        [v.mean for v in st],
                        yerr=[0.0 if math.isnan(v.ci) else v.ci for v in st],
                        fmt=style,
                        color=colour,
                        capsize=2,
                        label=f"{metric} {'DIS' if method == 'nudgeseg' else 'oracle'}",
                    )
                if seq == "grassmoss":
                    p = PAPER_TABLE_III[metric]
                    div = 1.0 if metric == "iou" else 100.0
                    ax.plot(
                        xs, [p[k] / div for k in keys], ":", color=colour, label=f"{metric} paper"
                    )
            ax.set_xlabel("ε_M (%)" if kind == "M" else "ε_A (degrees)")
            ax.set_title(
                f"{_paper_seq_name(seq)}: noise in flow {'magnitude' if kind == 'M' else 'angle'}"
            )
            ax.set_ylim(0, 1.05)
        axes[0].set_ylabel("IoU, DR_50, DR_75 (fractions)")
        axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.tight_layout()
        path = out / f"noise_{seq}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


# -------------------------------------------------------------------------- gallery


def _sort_worst_first(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    def key(r: dict[str, Any]) -> tuple[int, float, str, int]:
        if r.get("status") != "ok":
            return (0, 0.0, r["method"], int(r["trial"]))
        iou = r.get("iou")
        return (1, -1.0 if iou is None else float(iou), r["method"], int(r["trial"]))

    return sorted(rows, key=key)


def _gallery(res: _Results, root: Path, limit: int | None) -> str:
    e = html.escape
    rows = _sort_worst_first(res.rows)
    if limit is not None:
        rows = rows[:limit]
    parts = [f"<h2>Gallery: {len(rows)} trials, worst first</h2>", "<div class='gallery'>"]
    for r in rows:
        d = str(r.get("trial_dir", ""))
        head = f"{r['sequence']} trial {r['trial']} (seed {r.get('seed')}) · {r['method']}" + (
            "" if r["noise"] == "none" else f" · noise {r['noise']}"
        )
        if r.get("status") == "ok":

            def f(v: Any, digits: int = 2) -> str:
                return "–" if v is None else f"{float(v):.{digits}f}"

            info = (
                f"IoU {f(r.get('iou'))} · DR50 {f(r.get('dr50'))} · DR75 {f(r.get('dr75'))} · "
                f"IoU_s {f(r.get('iou_s'))} · {r.get('nudges')} nudges · "
                f"{r.get('segments')} segments / {r.get('objects')} objects"
                + (f" · {r['termination']}" if r.get("termination") else "")
            )
        else:
            info = f"FAILED: {r.get('error')}"
        parts.append(f"<div class='trial'><p><b>{e(head)}</b><br>{e(info)}</p>")
        for name, title in (
            ("first.png", "first frame"),
            ("final.png", "final masks | ground truth"),
            ("run.gif", "animation"),
        ):
            if d and (root / d / name).is_file():
                src = e(f"{d}/{name}")
                parts.append(
                    f"<a href='{src}'><img loading='lazy' src='{src}' title='{e(title)}' "
                    f"alt='{e(title)}'></a>"
                )
        lines = _anatomy_lines(r)
        if lines:
            parts.append("<p class='anatomy'>" + "<br>".join(e(x) for x in lines) + "</p>")
        if r.get("status") != "ok" and r.get("traceback"):
            parts.append(f"<pre>{e(str(r['traceback']))}</pre>")
        parts.append("</div>")
    parts.append("</div>")
    return "\n".join(parts)


_CSS = """
body { font-family: sans-serif; margin: 1.5em; }
table { border-collapse: collapse; margin-bottom: 0.5em; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 2px 6px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
p.note { font-size: 0.8em; color: #444; max-width: 60em; }
.trial { border-top: 1px solid #ccc; padding: 0.5em 0; }
.trial img { height: 180px; margin-right: 4px; }
p.anatomy { font-size: 0.8em; margin: 0.2em 0; }
pre { font-size: 0.75em; background: #f4f4f4; overflow-x: auto; }
"""


# ----------------------------------------------------------------------------- main


@dataclass(frozen=True)
class ReportFiles:
    """What :func:`write_report` wrote."""

    markdown: Path  # report.md
    html: Path  # report.html
    plots: tuple[Path, ...]  # PNG plots under plots/
    rows: int  # result keys reported (newest line of each)


def write_report(run_dir: str | Path, *, gallery_limit: int | None = None) -> ReportFiles:
    """Write ``report.md``, ``report.html`` and ``plots/`` of a run folder.

    Parameters
    ----------
    run_dir : str or Path
        A folder written by :func:`nudgeseg.eval.runner.run_eval`.
    gallery_limit : int, optional
        At most this many trials in the HTML gallery (worst first); ``None`` for all.

    Returns
    -------
    ReportFiles

    Raises
    ------
    ValueError
        If ``run_dir`` is not a folder or holds no ``results.jsonl``, or on a negative
        ``gallery_limit``.
    """
    root = Path(run_dir)
    if not root.is_dir():
        raise ValueError(f"run folder {str(run_dir)!r} does not exist")
    results_path = root / RESULTS_NAME
    if not results_path.is_file():
        raise ValueError(f"{root} holds no {RESULTS_NAME}: run 'nudgeseg eval --out {root}' first")
    if gallery_limit is not None and gallery_limit < 0:
        raise ValueError(f"gallery_limit must be >= 0, got {gallery_limit}")
    rf = ResultsFile(results_path)
    rows = list(rf.latest().values())
    res = _Results(rows)

    tables: list[Table | None] = [table_i(res), *table_ii(res), table_methods(res)]
    tables.append(table_paired(res))
    tables += [table_iii(res, s) for s in noise_sequences(res)]
    tables += [table_uois(res), table_timing(res), table_failures(res)]
    shown = [t for t in tables if t is not None]
    anatomy = tables_anatomy(res)
    plots = _plots(res, root / "plots")

    intro = (
        f"{len(res.ok)} successful and {len(res.failed)} failed trials "
        f"({len(res.sequences)} sequences, {len(res.methods)} methods) from {RESULTS_NAME}"
        + (f"; {rf.skipped_lines} unreadable lines skipped" if rf.skipped_lines else "")
        + ". Cells: mean ± half-width of the 95 % Student-t confidence interval over trials."
    )
    md = ["# NudgeSeg evaluation report", "", intro, ""]
    md += [t.markdown() for t in shown]
    if anatomy:
        md += ["## Failure anatomy", "", ANATOMY_INTRO, ""]
        md += [t.markdown() for t in anatomy]
    if plots:
        md += ["### Plots", ""]
        md += [f"![{p.stem}](plots/{p.name})" for p in plots]
        md.append("")
    md.append("Gallery of trials, worst first: report.html")
    md_path = root / "report.md"
    md_path.write_text("\n".join(md) + "\n")

    e = html.escape
    page = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>NudgeSeg evaluation: {e(root.name)}</title><style>{_CSS}</style></head><body>",
        "<h1>NudgeSeg evaluation report</h1>",
        f"<p>{e(intro)}</p>",
    ]
    page += [t.html() for t in shown]
    if anatomy:
        page += ["<h2>Failure anatomy</h2>", f"<p>{e(ANATOMY_INTRO)}</p>"]
        page += [t.html() for t in anatomy]
    page += [f"<p><img src='plots/{e(p.name)}' alt='{e(p.stem)}'></p>" for p in plots]
    page.append(_gallery(res, root, gallery_limit))
    page.append("</body></html>")
    html_path = root / "report.html"
    html_path.write_text("\n".join(page) + "\n")
    return ReportFiles(md_path, html_path, tuple(plots), len(rows))
