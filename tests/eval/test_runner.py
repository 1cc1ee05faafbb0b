"""The evaluation runner: planning, the results file, resume after a kill, failures, Ray."""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import multiprocessing as mp
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from nudgeseg.eval import methods as methods_module
from nudgeseg.eval.cli_eval import build_blocks, main
from nudgeseg.eval.methods import (
    ADDITION_METHODS,
    DEFAULT_METHODS,
    METHODS,
    TABLE_III_NOISE,
    EvalSettings,
    NoiseSetting,
    resolve_methods,
)
from nudgeseg.eval.runner import (
    LOCK_NAME,
    NOT_IN_TABLES,
    RESULTS_NAME,
    Block,
    ResultsFile,
    all_tables_blocks,
    plan_jobs,
    row_key,
    run_eval,
    settings_hash,
)
from nudgeseg.eval.sequences import EVAL_SEED_BASE, TUNING_SEEDS, resolve_sequence, trial_seed
from nudgeseg.perception.loop import ADDITIONS, NudgeSegConfig
from nudgeseg.sim.world import CameraConfig, WorldConfig

ROOT = Path(__file__).resolve().parents[2]
SMALL = EvalSettings(
    world=WorldConfig(camera=CameraConfig(width=160, height=120)),
    method=NudgeSegConfig(max_nudges=2),
)


# ----------------------------------------------------------------------- no simulation


def test_trial_seeds_are_disjoint_from_tuning_seeds() -> None:
    seeds = [trial_seed(t) for t in range(1000)]
    assert seeds[0] == EVAL_SEED_BASE and len(set(seeds)) == 1000
    assert not set(seeds) & set(TUNING_SEEDS)
    with pytest.raises(ValueError, match="trial index"):
        trial_seed(-1)


def test_sequences_follow_table_i_and_refuse_unknown_names(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    counts = {n: resolve_sequence(n).count_range for n in ("grassmoss", "rocks")}
    assert counts == {"grassmoss": (5, 8), "rocks": (5, 7)}
    with pytest.raises(ValueError, match="'legos'"):
        resolve_sequence("legos")
    with pytest.raises(ValueError, match="does not exist"):
        resolve_sequence("./no/such/folder")
    monkeypatch.delenv("NUDGESEG_YCB_DIR", raising=False)
    with pytest.raises(ValueError, match="--ycb-dir"):
        resolve_sequence("ycb")


def test_noise_settings_parse_and_name_themselves() -> None:
    assert [n.key for n in TABLE_III_NOISE] == ["none", "M5", "M10", "M20", "A10", "A20", "A30"]
    for n in TABLE_III_NOISE:
        assert NoiseSetting.parse(n.key) == n
    assert NoiseSetting.parse("M5A10") == NoiseSetting(5.0, 10.0)
    with pytest.raises(ValueError, match="'X5'"):
        NoiseSetting.parse("X5")
    with pytest.raises(ValueError, match="eps_angle_deg"):
        NoiseSetting(eps_angle_deg=200.0)


def test_methods_registry() -> None:
    assert resolve_methods("nudgeseg, passive-fh,nudgeseg") == ("nudgeseg", "passive-fh")
    assert resolve_methods("all") == DEFAULT_METHODS
    assert resolve_methods("additions") == ADDITION_METHODS
    assert set(DEFAULT_METHODS) | set(ADDITION_METHODS) == set(METHODS)
    assert not set(ADDITION_METHODS) & {m for b in all_tables_blocks() for m in b.methods}
    with pytest.raises(ValueError, match="'mask-rcnn'"):
        resolve_methods("nudgeseg,mask-rcnn")
    # Each ablation changes exactly what its name says.
    from nudgeseg.eval.methods import base_spec, method_spec

    base = base_spec(resolve_sequence("rocks"), 3, SMALL, NoiseSetting())
    assert base.seed == trial_seed(3)
    assert method_spec("nudgeseg", base) == base
    assert method_spec("nudgeseg-quadrotor", base).robot == "quadrotor"
    assert method_spec("oracle-flow", base).flow == "oracle"
    assert method_spec("single-large-nudge", base).method.single_large_nudge
    assert method_spec("random-policy", base).method.policy.kind == "random"
    assert not method_spec("no-propagation", base).method.propagation
    assert not method_spec("no-verification", base).method.verification
    # paper: the method as printed, with the run's budget (SMALL: 2, not paper()'s 15).
    paper = method_spec("paper", base)
    assert paper.method == dataclasses.replace(NudgeSegConfig.paper(), max_nudges=2)
    assert paper.method != base.method and paper.method.max_nudges == 2
    assert dataclasses.replace(paper, method=base.method) == base  # nothing else changes
    # without-X: exactly one switch of the defaults is off, the one of addition X.
    for name in ADDITIONS:
        spec = method_spec(f"without-{name}", base)
        assert spec.method == base.method.without(name) != base.method
        assert dataclasses.replace(spec, method=base.method) == base
    with pytest.raises(ValueError, match="passive"):
        method_spec("passive-fh", base)


def test_plan_groups_passive_methods_with_the_nudgeseg_interaction() -> None:
    blocks = [
        Block(("rocks",), ("nudgeseg", "oracle-flow", "passive-fh", "passive-ws")),
        Block(("rocks",), ("nudgeseg", "passive-fh"), (NoiseSetting(eps_angle_deg=10.0),)),
    ]
    jobs = plan_jobs(blocks, trials=2, settings=SMALL)
    got = [(j.trial, j.noise.key, j.methods) for j in jobs]
    assert got == [
        (0, "none", ("oracle-flow",)),
        (0, "none", ("nudgeseg", "passive-fh", "passive-ws")),
        (0, "A10", ("nudgeseg",)),  # passive methods see no flow: no noisy variant
        (1, "none", ("oracle-flow",)),
        (1, "none", ("nudgeseg", "passive-fh", "passive-ws")),
        (1, "A10", ("nudgeseg",)),
    ]
    done = {("rocks", 0, "nudgeseg", "none"), ("rocks", 1, "passive-ws", "none")}
    jobs = plan_jobs(blocks, trials=[0, 1], settings=SMALL, done=done)
    got = [(j.trial, j.noise.key, j.methods) for j in jobs]
    assert (0, "none", ("passive-fh", "passive-ws")) in got
    assert (1, "none", ("nudgeseg", "passive-fh")) in got
    keys = [k for j in jobs for k in j.keys]
    assert len(keys) == len(set(keys)) == 2 * 5 - 2
    with pytest.raises(ValueError, match="'bogus'"):
        plan_jobs([Block(("rocks",), ("bogus",))], trials=1, settings=SMALL)


def test_plan_runs_each_scene_with_all_its_methods_and_noises_in_a_row() -> None:
    """Workers keep the last scenes they built (reuse_scene): the plan must come scene
    by scene, whatever order the blocks list sequences and noises in."""
    blocks = [
        Block(("rocks", "grassmoss"), ("nudgeseg", "paper")),
        Block(("grassmoss",), ("nudgeseg",), (NoiseSetting(eps_angle_deg=10.0),)),
    ]
    jobs = plan_jobs(blocks, trials=2, settings=SMALL)
    scenes = [(j.trial, j.sequence.name) for j in jobs]
    runs = [scenes[0]] + [b for a, b in zip(scenes, scenes[1:], strict=False) if a != b]
    assert runs == [(0, "rocks"), (0, "grassmoss"), (1, "rocks"), (1, "grassmoss")]
    assert [
        (j.noise.key, j.methods) for j in jobs if (j.trial, j.sequence.name) == (0, "grassmoss")
    ] == [
        ("none", ("nudgeseg",)),
        ("none", ("paper",)),
        ("A10", ("nudgeseg",)),
    ]


def test_all_covers_every_table(ycb_dir: Path) -> None:
    blocks = all_tables_blocks()
    settings = dataclasses.replace(SMALL, ycb_dir=str(ycb_dir))
    keys = {k for j in plan_jobs(blocks, trials=1, settings=settings) for k in j.keys}
    # Tables I-II: every method but the learned flows and the without-* ones on the
    # four sequences; Table III: 6 noisy settings x 2 flows.
    assert NOT_IN_TABLES == ("learned-flow", "learned-rho", "pwc-flow", *ADDITION_METHODS)
    assert len(keys) == 4 * (len(METHODS) - len(NOT_IN_TABLES)) + 6 * 2
    assert not any(k[2] in ("pwc-flow", "learned-flow", "learned-rho") for k in keys)
    assert ("grassmoss", 0, "oracle-flow", "A30") in keys


def test_cli_blocks_and_errors(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    import argparse

    ns = argparse.Namespace(
        all=False, sequence=["rocks,grassmoss"], methods="nudgeseg", noise="table3"
    )
    (b,) = build_blocks(ns)
    assert b.sequences == ("rocks", "grassmoss") and b.noises == TABLE_III_NOISE
    ns = argparse.Namespace(all=True, sequence=None, methods="nudgeseg", noise="none")
    assert [blk.methods for blk in build_blocks(ns)] == [("nudgeseg",), ("nudgeseg",)]
    never = tmp_path / "never"
    assert main(["eval", "--sequence", "legos", "--out", str(never)]) == 2
    assert "unknown sequence 'legos'" in capsys.readouterr().err
    assert not never.exists()  # bad input creates nothing
    assert main(["eval", "--sequence", "rocks", "--methods", "mrcnn", "--out", "/x"]) == 2
    assert "'mrcnn'" in capsys.readouterr().err
    assert main(["eval", "--out", "/x"]) == 2
    assert "--sequence" in capsys.readouterr().err
    assert main(["eval", "--sequence", "ycb", "--ycb-dir", "/no/ycb", "--out", "/x"]) == 2
    assert "'/no/ycb'" in capsys.readouterr().err
    assert main(["report", "/no/such/run"]) == 2
    assert "does not exist" in capsys.readouterr().err


def _append_many(path: str, tag: int) -> None:
    rf = ResultsFile(path)
    for i in range(100):
        rf.append(
            [{"sequence": "s", "trial": i, "method": f"m{tag}", "noise": "none", "x": "y" * 500}]
        )


def test_results_file_appends_whole_lines_and_skips_a_torn_one(tmp_path: Path) -> None:
    path = tmp_path / RESULTS_NAME
    rf = ResultsFile(path)
    rf.append([{"sequence": "s", "trial": 0, "method": "m", "noise": "none", "iou": float("nan")}])
    with open(path, "a") as f:
        f.write('{"sequence": "s", "trial": 1, "meth')  # a run killed mid-write
    rf.append([{"sequence": "s", "trial": 2, "method": "m", "noise": "none", "iou": 0.5}])
    rows = rf.read()
    assert [r["trial"] for r in rows] == [0, 2] and rf.skipped_lines == 1
    assert rows[0]["iou"] is None  # NaN is written as null
    # Concurrent writers (no MuJoCo here, so fork is safe) never interleave lines.
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_append_many, args=(str(path), k)) for k in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    rows = rf.read()
    assert rf.skipped_lines == 1 and len(rows) == 2 + 300
    assert len(rf.latest()) == 302


# ------------------------------------------------------------------ failures, settings


def _boom(spec: Any) -> Any:
    raise RuntimeError("boom in configure")


def test_failed_trials_are_recorded_and_the_run_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # nudgeseg fails before simulating anything; its passive riders report why.
    monkeypatch.setitem(
        methods_module.METHODS,
        "nudgeseg",
        dataclasses.replace(METHODS["nudgeseg"], configure=_boom),
    )
    summary = run_eval(
        tmp_path,
        [Block(("rocks",), ("nudgeseg", "passive-fh"))],
        trials=2,
        settings=SMALL,
        progress=False,
    )
    assert summary.written == summary.failed == 4
    rows = ResultsFile(tmp_path / RESULTS_NAME).read()
    assert Counter(r["method"] for r in rows) == {"nudgeseg": 2, "passive-fh": 2}
    for r in rows:
        assert r["status"] == "error" and "boom in configure" in r["error"]
        assert "_boom" in r["traceback"]
    assert all("interaction" in r["error"] for r in rows if r["method"] == "passive-fh")
    # A restart skips failed keys; retry_failed runs them again.
    again = run_eval(
        tmp_path, [Block(("rocks",), ("nudgeseg",))], trials=2, settings=SMALL, progress=False
    )
    assert again.jobs == 0 and again.skipped_keys == 2
    retry = run_eval(
        tmp_path,
        [Block(("rocks",), ("nudgeseg",))],
        trials=2,
        settings=SMALL,
        progress=False,
        retry_failed=True,
    )
    assert retry.jobs == 2


def test_a_folder_keeps_one_set_of_settings_and_one_writer(tmp_path: Path) -> None:
    rf = ResultsFile(tmp_path / RESULTS_NAME)
    row = {"sequence": "rocks", "trial": 0, "method": "nudgeseg", "noise": "none", "status": "ok"}
    rf.append([row | {"settings_hash": settings_hash(SMALL)}])
    block = [Block(("rocks",), ("nudgeseg",))]
    assert run_eval(tmp_path, block, trials=1, settings=SMALL, progress=False).jobs == 0
    other = dataclasses.replace(SMALL, robot="quadrotor")
    with pytest.raises(ValueError, match="other settings.*robot"):
        run_eval(tmp_path, block, trials=1, settings=other, progress=False)
    # Without run.json the lines' own settings hash still refuses other settings.
    (tmp_path / "run.json").unlink()
    bigger = dataclasses.replace(
        SMALL, world=WorldConfig(camera=CameraConfig(width=320, height=240))
    )
    with pytest.raises(ValueError, match="results of other settings.*settings hash"):
        run_eval(tmp_path, block, trials=1, settings=bigger, progress=False)
    assert run_eval(tmp_path, block, trials=1, settings=SMALL, progress=False).jobs == 0
    # A line without a hash in a folder without run.json has unknown settings.
    rf.append([row | {"trial": 1}])
    (tmp_path / "run.json").unlink()
    with pytest.raises(ValueError, match="run.json is missing"):
        run_eval(tmp_path, block, trials=2, settings=SMALL, progress=False)
    rf.path.write_text(rf.path.read_text().splitlines()[0] + "\n")
    assert run_eval(tmp_path, block, trials=1, settings=SMALL, progress=False).jobs == 0
    # A changed default deep in a config is named, with both values.
    was = SMALL.method.policy.tau_kappa
    policy = dataclasses.replace(SMALL.method.policy, tau_kappa=was + 8.0)
    other = dataclasses.replace(SMALL, method=dataclasses.replace(SMALL.method, policy=policy))
    named = rf"nudgeseg\.policy\.tau_kappa: {re.escape(repr(was))} -> {re.escape(repr(was + 8.0))}"
    with pytest.raises(ValueError, match=named):
        run_eval(tmp_path, block, trials=1, settings=other, progress=False)
    fd = os.open(tmp_path / LOCK_NAME, os.O_WRONLY | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        with pytest.raises(ValueError, match="another nudgeseg eval"):
            run_eval(tmp_path, block, trials=1, settings=SMALL, progress=False)
    finally:
        os.close(fd)


# --------------------------------------------------------------------------- resume


def _eval_cmd(out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "nudgeseg.eval.cli_eval",
        "eval",
        "--sequence",
        "rocks",
        "--trials",
        "3",
        "--methods",
        "nudgeseg,single-large-nudge",
        "--width",
        "160",
        "--height",
        "120",
        "--max-nudges",
        "2",
        "--workers",
        "1",
        "--out",
        str(out),
        "--no-progress",
        "--no-report",
    ]


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.is_file() else []


@pytest.mark.slow
def test_a_killed_run_resumes_with_every_trial_exactly_once(tmp_path: Path) -> None:
    out = tmp_path / "run"
    results = out / RESULTS_NAME
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.Popen(
        _eval_cmd(out),
        env=env,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    try:
        while not _lines(results):
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            assert time.monotonic() < deadline, "no result line within 120 s"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    before = _lines(results)
    assert 1 <= len(before) < 6, "the run finished before it could be killed"
    done = subprocess.run(
        _eval_cmd(out), env=env, cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert f"{len(before)} already done" in done.stdout
    after = _lines(results)
    assert after[: len(before)] == before  # nothing lost or rewritten
    keys = Counter(row_key(json.loads(line)) for line in after)
    expected = {
        ("rocks", t, m, "none") for t in range(3) for m in ("nudgeseg", "single-large-nudge")
    }
    assert set(keys) == expected and set(keys.values()) == {1}
    assert all(json.loads(line)["status"] == "ok" for line in after)
    # Each line says how much memory its worker had needed by then (a simulator and
    # its renderer alone take more than 100 MiB).
    assert all(100 < json.loads(line)["peak_rss_mib"] < 24 * 1024 for line in after)


# ------------------------------------------------------------------------------ Ray


@pytest.mark.slow
def test_ray_path_with_a_local_instance(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install ray)")
    ray.init(
        num_cpus=1,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}},
    )
    try:
        summary = run_eval(
            tmp_path,
            [Block(("rocks",), ("nudgeseg", "passive-ws"))],
            trials=1,
            settings=SMALL,
            ray_address="local",
            progress=False,
        )
    finally:
        ray.shutdown()
    assert summary.written == 2 and summary.failed == 0
    rows = ResultsFile(tmp_path / RESULTS_NAME).read()
    assert {r["method"] for r in rows} == {"nudgeseg", "passive-ws"}
    for r in rows:
        assert r["pid"] != os.getpid()  # ran in a Ray worker
        for name in ("first.png", "final.png", "run.gif"):
            assert (tmp_path / r["trial_dir"] / name).is_file()


# ------------------------------------------------------- exit status, retries, faults


def _raise(exc: BaseException) -> Any:
    def configure(spec: Any) -> Any:
        raise exc

    return configure


def _small_eval(out: Path, *extra: str) -> list[str]:
    return [
        "eval", "--sequence", "rocks", "--trials", "1", "--methods", "nudgeseg",
        "--width", "160", "--height", "120", "--max-nudges", "2", "--no-progress",
        "--no-report", "--out", str(out), *extra,
    ]  # fmt: skip


def test_eval_exits_1_when_trials_fail_and_says_so_on_every_rerun(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    nudgeseg = METHODS["nudgeseg"]
    monkeypatch.setitem(
        methods_module.METHODS,
        "nudgeseg",
        dataclasses.replace(nudgeseg, configure=_raise(ValueError("method refuses this scene"))),
    )
    out = tmp_path / "run"
    assert main(_small_eval(out)) == 1
    cap = capsys.readouterr()
    assert "1 run now (1 failed)" in cap.out
    assert f'1 of 1 trials failed; their errors are the lines with "status": "error" in {out}' in (
        cap.err
    )
    (row,) = ResultsFile(out / RESULTS_NAME).read()
    assert row["failure"] == "trial"
    # A failure of the trial is not rerun by default, but it is not forgotten either.
    assert main(_small_eval(out)) == 1
    cap = capsys.readouterr()
    assert "1 already done, 0 run now" in cap.out
    assert "1 planned trials failed in an earlier run and were not run again" in cap.err
    assert len(ResultsFile(out / RESULTS_NAME).read()) == 1


def test_environment_failures_are_rerun_by_default(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    nudgeseg = METHODS["nudgeseg"]
    full = OSError(28, "No space left on device")
    monkeypatch.setitem(
        methods_module.METHODS, "nudgeseg", dataclasses.replace(nudgeseg, configure=_raise(full))
    )
    out = tmp_path / "run"
    assert main(_small_eval(out)) == 1
    (row,) = ResultsFile(out / RESULTS_NAME).read()
    assert row["failure"] == "environment" and "No space left" in row["error"]
    # The cause is fixed: the rerun runs the trial again without --retry-failed.
    monkeypatch.setitem(methods_module.METHODS, "nudgeseg", nudgeseg)
    capsys.readouterr()
    assert main(_small_eval(out)) == 0
    assert (
        "1 run now (0 failed, 1 of them failed before and were retried)" in capsys.readouterr().out
    )
    rf = ResultsFile(out / RESULTS_NAME)
    assert [r["status"] for r in rf.read()] == ["error", "ok"]
    assert rf.latest()[("rocks", 0, "nudgeseg", "none")]["status"] == "ok"


def test_a_full_disk_costs_the_pictures_never_the_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from nudgeseg import io as nio

    real = nio.atomic_write_bytes

    def full_for_pictures(path: Any, data: bytes) -> None:
        if str(path).endswith(".png"):
            # What a full disk does: part of the data lands, then the write fails.
            with open(Path(path).parent / ".partial.tmp", "wb") as f:
                f.write(data[: len(data) // 2])
            os.unlink(Path(path).parent / ".partial.tmp")
            raise OSError(28, "No space left on device")
        real(path, data)

    monkeypatch.setattr(nio, "atomic_write_bytes", full_for_pictures)
    block = [Block(("rocks",), ("nudgeseg", "passive-fh"))]
    summary = run_eval(tmp_path, block, trials=1, settings=SMALL, progress=False)
    assert summary.failed == 0 and summary.written == 2
    rows = ResultsFile(tmp_path / RESULTS_NAME).read()
    assert {r["status"] for r in rows} == {"ok"}
    assert all("No space left" in r["picture_error"] for r in rows)
    assert not list(tmp_path.rglob("*.png")) and not list(tmp_path.rglob("*.tmp"))
    # The scores are those of a run with pictures.
    monkeypatch.setattr(nio, "atomic_write_bytes", real)
    again = tmp_path / "again"
    run_eval(again, block, trials=1, settings=SMALL, progress=False)
    clean = ResultsFile(again / RESULTS_NAME).read()
    assert [r["iou"] for r in clean] == [r["iou"] for r in rows]
    assert not any("picture_error" in r for r in clean)


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find the workers")
def test_killing_a_two_worker_eval_ends_its_workers_and_a_rerun_finishes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = _eval_cmd(out)
    cmd[cmd.index("--workers") + 1] = "2"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.Popen(
        cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    workers: list[int] = []
    try:
        while len(workers) < 2:
            assert proc.poll() is None, "the run ended before it could be killed"
            assert time.monotonic() < deadline, "no two workers within 120 s"
            workers = [p for p in _children(proc.pid) if "spawn_main" in _cmdline(p)]
            time.sleep(0.1)
        time.sleep(1.0)  # let them start their trials
        os.kill(proc.pid, signal.SIGKILL)  # the parent only, not its process group
        proc.wait()
        gone = time.monotonic() + 10
        while any(_alive(p) for p in workers) and time.monotonic() < gone:
            time.sleep(0.1)
        assert not any(_alive(p) for p in workers), "workers outlived their parent"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    before = _lines(results := out / RESULTS_NAME)
    done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    after = _lines(results)
    assert after[: len(before)] == before
    keys = Counter(row_key(json.loads(line)) for line in after)
    assert len(keys) == 6 and set(keys.values()) == {1}


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""
