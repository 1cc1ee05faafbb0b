"""The report: statistics with known answers, and a small evaluation end to end."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from nudgeseg.eval.anatomy import NUDGE_OUTCOMES, OBJECT_CLASSES
from nudgeseg.eval.methods import EvalSettings, NoiseSetting
from nudgeseg.eval.report import (
    PAPER_TABLE_I,
    PAPER_TABLE_II,
    PAPER_TABLE_III,
    mean_ci,
    write_report,
)
from nudgeseg.eval.runner import RESULTS_NAME, Block, ResultsFile, row_key, run_eval
from nudgeseg.perception.loop import NudgeSegConfig
from nudgeseg.sim.world import CameraConfig, WorldConfig


def test_mean_ci_known_answers() -> None:
    # n = 4, mean 2.5, s = sqrt(5/3); t_{0.975, 3} = 3.182446...
    st = mean_ci([1.0, 2.0, 3.0, 4.0])
    assert st.n == 4 and st.mean == pytest.approx(2.5)
    assert st.ci == pytest.approx(3.182446305 * math.sqrt(5.0 / 3.0) / 2.0, rel=1e-6)
    assert st.format(digits=2) == "2.50 ± 2.05"
    # Undefined values (None, NaN: IoU_s of a trial that found nothing) are left out.
    st = mean_ci([0.5, None, float("nan")])
    assert (st.n, st.mean) == (1, 0.5) and math.isnan(st.ci) and st.format() == "0.50"
    assert mean_ci([]).format() == "–"
    # Constant values: zero width.
    assert mean_ci([0.7] * 5).ci == pytest.approx(0.0)
    assert mean_ci([0.2, 0.4]).format(scale=100, digits=1) == "30.0 ± 127.1"


def test_paper_numbers_are_the_papers() -> None:
    # A few cells read off the paper's LaTeX (Tables I-III), to catch typos in the constants.
    assert PAPER_TABLE_I["ycb"] == {"N": "5-9", "N_avg": 6.3}
    assert PAPER_TABLE_II["iou"]["rocks"] == (0.87, 0.63, 0.16, 0.17, 0.11, 0.13)
    assert PAPER_TABLE_II["dr50"]["ycb-attached"][0] == 82.0
    assert PAPER_TABLE_II["dr75"]["grassmoss"] == (86.3, 64.4, 10.1, 9.9, 7.4, 6.3)
    assert PAPER_TABLE_II["iou_s"]["ycb"][2] == 0.96
    assert PAPER_TABLE_III["dr75"]["A30"] == 17 and PAPER_TABLE_III["iou"]["M10"] == 0.70
    for block in PAPER_TABLE_II.values():
        assert set(block) == set(PAPER_TABLE_I) and {len(v) for v in block.values()} == {6}


def _row(seq: str, trial: int, method: str, iou: float | None, **kw: object) -> dict[str, object]:
    base: dict[str, object] = {
        "sequence": seq,
        "trial": trial,
        "seed": 1000 + trial,
        "method": method,
        "noise": "none",
        "status": "ok",
        "iou": iou,
        "dr50": 1.0,
        "dr75": 0.5,
        "iou_s": iou,
        "nudges": 4,
        "count": 6,
        "seconds": 1.0,
        "metrics": {"overlap_f": 0.25},
        "trial_dir": "",
    }
    base.update(kw)
    return base


def test_report_of_constructed_results(tmp_path: Path) -> None:
    rf = ResultsFile(tmp_path / RESULTS_NAME)
    rf.append(
        [
            _row("rocks", 0, "nudgeseg", 0.2, peak_rss_mib=512.4),
            _row("rocks", 1, "nudgeseg", 0.4, nudges=6, peak_rss_mib=733.6),
            _row("rocks", 2, "nudgeseg", None, status="error", error="RuntimeError: sim fault"),
            _row("rocks", 0, "passive-fh", None, status="error", error="OSError: disk full"),
            _row("rocks", 0, "nudgeseg", 0.9, noise="A30"),
        ]
    )
    # A retried key: the retry counts (a later line can replace a failure, never a success).
    rf.append([_row("rocks", 0, "passive-fh", 0.3)])
    rep = write_report(tmp_path)
    md = rep.markdown.read_text()
    table_i = re.search(r"^\| Rocks \| 5-7 \| 5-7 \|.*$", md, flags=re.M)
    assert table_i is not None
    # mean N_i 6.0, N_avg (4 + 6) / 2 = 5.0 beside the paper's 5.2, 2 trials + 1 failed.
    assert "| 6.0 ± 0.0 | 5.0 ± 12.7 | 5.2 | 2 (1 failed) |" in table_i.group(0)
    iou_ii = md.split("### Table II (a)")[1].split("###")[0]
    assert "| Rocks | 0.30 ± 1.27 | 0.87 |" in iou_ii  # ours, then the paper's NudgeSeg
    assert "| 0.30 |" in iou_ii  # passive-fh: the retried line (0.3), not the failure
    assert "### Table III: Rocks" in md and "| 0.90 |" in md.split("### Table III")[1]
    assert "| 25.0 ± 0.0 |" in md  # UOIS overlap F in percent
    assert "sim fault" in md
    # The time table gives each method's largest worker memory ("-" where none is known).
    timing = md.split("### Time per trial")[1].split("###")[0]
    assert "peak worker memory, MiB" in timing
    assert re.search(r"^\| nudgeseg \|.*\| 734 \|$", timing, flags=re.M)
    assert re.search(r"^\| passive-fh \|.*\| - \|$", timing, flags=re.M)
    page = rep.html.read_text()
    # Gallery: the failure first, then increasing IoU.
    heads = re.findall(r"<b>rocks trial (\d) \(seed \d+\) · ([a-z-]+)( · noise A30)?</b>", page)
    assert heads[0] == ("2", "nudgeseg", "")
    assert heads[1:] == [
        ("0", "nudgeseg", ""),
        ("0", "passive-fh", ""),
        ("1", "nudgeseg", ""),
        ("0", "nudgeseg", " · noise A30"),
    ]
    assert (tmp_path / "plots" / "noise_rocks.png").is_file()
    with pytest.raises(ValueError, match="results.jsonl"):
        write_report(tmp_path / "plots")


def test_paper_method_stands_beside_nudgeseg(tmp_path: Path) -> None:
    rf = ResultsFile(tmp_path / RESULTS_NAME)
    rf.append(
        [
            _row("rocks", 0, "nudgeseg", 0.6),
            _row("rocks", 0, "paper", 0.4, nudges=9),
            _row("rocks", 0, "single-large-nudge", 0.2, nudges=1),
        ]
    )
    md = write_report(tmp_path).markdown.read_text()
    table_i = md.split("### Table I:")[1].split("###")[0]
    assert "| N_avg NudgeSeg (ours) | N_avg paper method (ours) | N_avg (paper) |" in table_i
    assert "| 4.0 | 9.0 | 5.2 |" in table_i  # nudgeseg's, the paper method's, the paper's
    iou_ii = md.split("### Table II (a)")[1].split("###")[0]
    header = (
        "| Sequence | nudgeseg (ours) | paper (ours) | paper: NudgeSeg (mono) "
        "| single-large-nudge (ours) | paper: 0-MMS (event) |"
    )
    assert header in iou_ii
    assert "| Rocks | 0.60 | 0.40 | 0.87 | 0.20 | 0.63 |" in iou_ii
    everything = md.split("### All methods")[1].split("###")[0]
    assert "| Rocks | paper | 0.40 |" in everything


@pytest.mark.slow
def test_small_evaluation_end_to_end(tmp_path: Path) -> None:
    """Two sequences, two trials, two methods (plus one noisy setting), small images,
    two worker processes; the report holds Tables I-III and the gallery its trials."""
    settings = EvalSettings(
        world=WorldConfig(camera=CameraConfig(width=160, height=120)),
        method=NudgeSegConfig(max_nudges=3),
    )
    blocks = [
        Block(("rocks", "grassmoss"), ("nudgeseg", "passive-fh")),
        Block(("grassmoss",), ("nudgeseg",), (NoiseSetting(eps_angle_deg=30.0),)),
    ]
    summary = run_eval(tmp_path, blocks, trials=2, settings=settings, workers=2, progress=False)
    assert (summary.planned_keys, summary.written, summary.jobs) == (10, 10, 6)
    lines = (tmp_path / RESULTS_NAME).read_text().splitlines()
    rows = [json.loads(x) for x in lines]
    assert len({row_key(r) for r in rows}) == 10
    failed = [r["error"] for r in rows if r["status"] != "ok"]
    assert not failed, failed
    for r in rows:
        for field in (
            "sequence",
            "trial",
            "seed",
            "method",
            "iou",
            "dr50",
            "dr75",
            "iou_s",
            "nudges",
            "seconds",
        ):
            assert field in r
        assert 0.0 <= r["iou"] <= 1.0 and r["seed"] == 1000 + r["trial"]
        assert (tmp_path / r["trial_dir"] / "final.png").is_file()
        assert (tmp_path / r["trial_dir"] / "run.gif").is_file()
        # Evaluations leave out the full-size picture of every nudge (run.gif has them).
        assert not list((tmp_path / r["trial_dir"]).glob("step_*.png"))
        if r["method"] == "passive-fh":
            assert r["initial_frame_ok"]
            assert 0 <= r["best_index"] < r["frames_scored"]
            # Passive frames: the initial one and one after every nudge of nudgeseg's run.
            twin = next(
                x
                for x in rows
                if x["method"] == "nudgeseg"
                and x["noise"] == "none"
                and x["sequence"] == r["sequence"]
                and x["trial"] == r["trial"]
            )
            assert r["frames_scored"] == twin["nudges"] + 1
        if r["noise"] == "A30":
            assert r["eps_angle_deg"] == 30.0 and "@A30" in r["trial_dir"]
    # The same seed gives the same scene to every method of a trial.
    counts = {(r["sequence"], r["trial"]): set() for r in rows}
    for r in rows:
        counts[(r["sequence"], r["trial"])].add(r["count"])
    assert all(len(v) == 1 for v in counts.values())

    rep = write_report(tmp_path)
    md = rep.markdown.read_text()
    for title in (
        "Table I",
        "Table II (a)",
        "Table II (b)",
        "Table II (c)",
        "Table II (d)",
        "Table III: GrassMoss",
        "Unseen-object",
    ):
        assert f"### {title}" in md, title
    assert re.search(r"^\| Rocks \|", md, flags=re.M) and re.search(
        r"^\| GrassMoss \|", md, flags=re.M
    )
    assert "paper: NudgeSeg (mono)" in md and "| 0.87 |" in md  # the paper's Rocks IoU
    assert {p.name for p in rep.plots} >= {"bars_iou.png", "bars_dr50.png", "noise_grassmoss.png"}
    page = rep.html.read_text()
    assert page.count("<div class='trial'>") == 10
    assert page.count("run.gif") >= 10
    ious = [float(x) for x in re.findall(r"IoU ([0-9.]+) · DR50", page)]
    assert ious == sorted(ious) and len(ious) == 10
    assert np.isfinite(ious).all()


def _anatomy(objects: dict[str, int], nudges: dict[str, int]) -> dict[str, object]:
    per = [
        {"label": i + 1, "name": f"obj{i + 1}", "class": c, "iou": 0.7499}
        for i, c in enumerate(c for c, n in objects.items() for _ in range(n))
    ]
    return {
        "objects": {c: objects.get(c, 0) for c in OBJECT_CLASSES},
        "nudges": {o: nudges.get(o, 0) for o in NUDGE_OUTCOMES},
        "per_object": per,
        "per_nudge": [],
    }


def _section_rows(md: str, title: str) -> list[list[str]]:
    table = md.split(f"### {title}")[1].split("###")[0]
    return [
        [c.strip() for c in line.strip("|").split("|")]
        for line in table.splitlines()
        if line.startswith("| ") and not line.startswith("| Sequence")
    ]


def test_failure_anatomy_section(tmp_path: Path) -> None:
    rf = ResultsFile(tmp_path / RESULTS_NAME)
    a0 = _anatomy(
        {"well": 3, "merged": 2, "never_moved_in_pile": 1},
        {"no_contact": 1, "moved_something_new": 3},
    )
    a1 = _anatomy({"well": 1, "partial": 1}, {"moved_only_finished": 2, "nothing_moved": 1})
    rf.append(
        [
            _row("ycb", 0, "nudgeseg", 0.6, anatomy=a0),
            _row("ycb", 1, "nudgeseg", 0.5, anatomy=a1),
            _row("ycb", 2, "nudgeseg", 0.4),  # an older line without the field
            _row("ycb", 0, "passive-fh", 0.3),
        ]
    )
    rep = write_report(tmp_path)
    md = rep.markdown.read_text()
    assert "## Failure anatomy" in md
    objects = _section_rows(md, "Failure anatomy: ground-truth objects by class (%)")
    assert len(objects) == 1  # nudgeseg only: the passive method has no anatomy
    seq, method, trials, total, *cells = objects[0]
    assert (seq, method, trials, total) == ("YCB", "nudgeseg", "2", "8")
    shares = dict(zip(OBJECT_CLASSES, map(float, cells), strict=True))
    assert shares["well"] == 50.0 and shares["merged"] == 25.0 and shares["partial"] == 12.5
    assert sum(shares.values()) == pytest.approx(100.0, abs=0.2)
    (nudge_row,) = _section_rows(md, "Failure anatomy: nudges by outcome (%)")
    assert nudge_row[2:4] == ["2", "7"]
    cells = nudge_row[4:]
    assert sum(map(float, cells)) == pytest.approx(100.0, abs=0.2)
    page = rep.html.read_text()
    assert "<h2>Failure anatomy</h2>" in page
    assert "objects: well 3 · merged 2 · never_moved_in_pile 1" in page
    assert "4 obj4: merged (IoU 0.74)" in page  # rounded down: not shown as 0.75


def test_report_without_anatomy_has_no_section(tmp_path: Path) -> None:
    rf = ResultsFile(tmp_path / RESULTS_NAME)
    rf.append([_row("rocks", 0, "nudgeseg", 0.2), _row("rocks", 1, "nudgeseg", 0.4)])
    rep = write_report(tmp_path)
    md = rep.markdown.read_text()
    assert "Failure anatomy" not in md and "### Table II (a)" in md
    assert "class='anatomy'" not in rep.html.read_text()


def test_anatomy_rows_of_flow_noises_come_in_table_iii_order(tmp_path: Path) -> None:
    """Whatever order the result lines came in (workers finish in any order)."""
    rf = ResultsFile(tmp_path / RESULTS_NAME)
    a = _anatomy({"well": 1}, {"moved_something_new": 1})
    noises = ["A20", "M5", "none", "A10"]
    rf.append([_row("grassmoss", 0, "nudgeseg", 0.5, noise=n, anatomy=a) for n in noises])
    md = write_report(tmp_path).markdown.read_text()
    names = [r[1] for r in _section_rows(md, "Failure anatomy: ground-truth objects by class (%)")]
    assert names == [
        "nudgeseg",
        "nudgeseg (noise M5)",
        "nudgeseg (noise A10)",
        "nudgeseg (noise A20)",
    ]


def test_anatomy_by_object_pools_each_kind_over_the_trials(tmp_path: Path) -> None:
    def anatomy(objs: list[tuple[str, str, float, str]]) -> dict[str, object]:
        per = [
            {"label": i + 1, "name": n, "class": c, "iou": iou, "why": why}
            for i, (n, c, iou, why) in enumerate(objs)
        ]
        counts = {c: sum(o["class"] == c for o in per) for c in OBJECT_CLASSES}
        return {"objects": counts, "nudges": {}, "per_object": per, "per_nudge": []}

    box, can = "003_cracker_box", "005_tomato_soup_can"
    t0 = anatomy([(box, "well", 0.9, ""), (can, "merged", 0.2, ""), ("a+b", "partly", 0.6, "")])
    t1 = anatomy([(box, "partly", 0.6, ""), (can, "toppled_or_lost", 0.0, "not_visible")])
    noisy = anatomy([(box, "merged", 0.0, "")])
    rocks = anatomy([("rock0", "well", 0.8, ""), ("rock1", "partly", 0.6, "")])
    rf = ResultsFile(tmp_path / RESULTS_NAME)
    rf.append(
        [
            _row("ycb", 0, "nudgeseg", 0.6, anatomy=t0),
            _row("ycb", 1, "nudgeseg", 0.5, anatomy=t1),
            _row("ycb", 0, "nudgeseg", 0.1, noise="M5", anatomy=noisy),  # left out
            _row("rocks", 0, "nudgeseg", 0.7, anatomy=rocks),  # one kind: left out
        ]
    )
    md = write_report(tmp_path).markdown.read_text()
    title = "Failure anatomy by object: ground-truth objects of each kind by class (%)"
    rows = _section_rows(md, title)
    assert [r[:5] for r in rows] == [
        ["YCB", "nudgeseg", box, "2", "0.75"],
        ["YCB", "nudgeseg", can, "2", "0.20"],  # the hidden one is not scored
        ["YCB", "nudgeseg", "glued group", "1", "0.60"],
    ]
    shares = [dict(zip(OBJECT_CLASSES, map(float, r[5:]), strict=True)) for r in rows]
    assert shares[0]["well"] == 50.0 and shares[0]["partly"] == 50.0
    assert shares[1]["merged"] == 50.0 and shares[1]["toppled_or_lost"] == 50.0


def test_paired_table_differences_the_same_trials(tmp_path: Path) -> None:
    # random-policy minus nudgeseg, trial by trial: IoU -0.1, -0.3, +0.1 on trials 0-2;
    # trial 3 has only a nudgeseg line and trial 2's random-policy nudges 7 against 4.
    rf = ResultsFile(tmp_path / RESULTS_NAME)
    rf.append(
        [
            _row("ycb", 0, "nudgeseg", 0.6),
            _row("ycb", 1, "nudgeseg", 0.7),
            _row("ycb", 2, "nudgeseg", 0.5),
            _row("ycb", 3, "nudgeseg", 0.9),
            _row("ycb", 0, "random-policy", 0.5, dr75=0.25),
            _row("ycb", 1, "random-policy", 0.4, dr75=0.25),
            _row("ycb", 2, "random-policy", 0.6, nudges=7, dr75=0.25),
            _row("ycb", 1, "random-policy", 0.1, noise="A30"),  # noisy flow: left out
            _row("rocks", 0, "random-policy", 0.3),  # no nudgeseg to pair with: no row
        ]
    )
    md = write_report(tmp_path).markdown.read_text()
    rows = _section_rows(md, "Paired against nudgeseg")
    assert [r[:2] for r in rows] == [["YCB", "random-policy"]]
    st = mean_ci([-0.1, -0.3, 0.1])
    assert rows[0][2] == f"{st.mean:+.3f} ± {st.ci:.3f} (1 / 2)"
    assert rows[0][3] == "-25.0 ± 0.0"  # DR_75 in points: 25 % against 50 % on each trial
    nudges = mean_ci([0, 0, 3])
    assert rows[0][4] == f"{nudges.mean:+.1f} ± {nudges.ci:.1f}"
    assert rows[0][5] == "3"
