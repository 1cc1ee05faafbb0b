"""Run evaluations: trials as jobs, in worker processes or on Ray, resumable, one JSON line each.

Layout of a run folder ``DIR``
------------------------------
- ``results.jsonl``: one JSON object per line per (sequence, trial, method, noise)
  (:data:`KEY_FIELDS`), appended when the trial ends (under an ``flock``, flushed and
  ``fsync``-ed). A failed trial is a line too, with ``status: "error"``, its error, its
  ``failure`` class (``environment``: an OSError, MemoryError or dead worker; ``trial``:
  anything else) and a traceback summary; the run goes on. Every line carries
  ``settings_hash`` (:func:`settings_hash`), so lines of other settings are refused even
  without ``run.json``. A picture that cannot be written (a full disk) costs the picture,
  not the line: the line has ``picture_error``.
- ``run.json``: the settings that change results (image size, robot, budget, configs) and
  the command lines that wrote to ``DIR``. A restart with other settings is refused, so
  one folder never mixes incomparable numbers.
- ``trials/<sequence>/t<trial>/<method>[@<noise>]/``: each trial's pictures
  (``first.png``, ``final.png`` = masks beside ground truth, ``run.gif``, labels, ...).
  The full-size picture of every nudge (``step_NN.png``) is left out: at 800x600 it made
  ``--all`` write 26 GB; ``run.gif`` shows every step, and ``nudgeseg run`` with the
  trial's objects and seed writes them all.

Resume
------
A restarted run reads ``results.jsonl`` and skips every key that succeeded and every key
whose failure was a property of the trial; keys that failed for the machine's sake are
run again (``retry_failed`` runs every failed key again). A key's accepted line is its
first success, else its newest failure; a later line for a key that succeeded is a
duplicate, reported and ignored. Lines are written whole with one ``write`` under the
lock, so a killed run leaves at most an incomplete last line, which is reported and
ignored, and the trials that were running have no line and are simply run again. Only
one run may write to ``DIR`` at a time (``DIR/.eval.lock``). :attr:`EvalSummary.exit_status`
is 1 while any planned key's accepted line is a failure.

Jobs
----
A job is one simulated interaction: one active method on one trial at one noise setting.
The passive baselines ride with the ``nudgeseg`` job of their trial (noise none) because
they score that job's frames; if ``nudgeseg`` itself is done or not requested, the job
re-runs the (deterministic) interaction without recording it. Jobs are ordered by trial
first, so a partial run covers every sequence and method evenly.

Parallelism
-----------
``workers == 1`` runs jobs in this process. ``workers > 1`` uses a process pool with the
``spawn`` start method: MuJoCo's EGL contexts must never be inherited by a fork, and each
worker builds its own. A worker that dies (a crash in native code) breaks the pool; the
pool is rebuilt and the jobs that were running are retried once, then recorded as
failures. Workers end with their parent, however it ends (``PR_SET_PDEATHSIG`` and a
watch on the parent id); Ctrl-C or SIGTERM of the parent terminates them at once.
``ray_address`` sends jobs to a Ray cluster as ``ray.remote`` tasks: a worker machine
writes the trial's pictures in a temporary folder and returns them, and this process
writes them and the result lines. Every Ray node needs ``nudgeseg`` installed
(same version) and the YCB folder at the same path.
"""

from __future__ import annotations

import builtins
import contextlib
import dataclasses
import datetime as _dt
import fcntl
import hashlib
import json
import os
import resource
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nudgeseg import io
from nudgeseg.eval.methods import (
    ADDITION_METHODS,
    METHODS,
    TABLE_III_NOISE,
    EvalSettings,
    MethodRun,
    NoiseSetting,
    active_run,
    base_spec,
    interaction_frames,
    method_spec,
    run_passive,
    write_active_pictures,
    write_passive_pictures,
)
from nudgeseg.eval.sequences import (
    DEFAULT_TRIALS,
    MAX_TRIALS,
    TABLE_SEQUENCES,
    SequenceSpec,
    resolve_sequence,
    trial_seed,
)
from nudgeseg.eval.trial import run_trial

__all__ = [
    "ENVIRONMENT_ERRORS",
    "KEY_FIELDS",
    "MAX_WORKERS",
    "RESULTS_NAME",
    "Block",
    "EvalSummary",
    "Job",
    "ResultsFile",
    "NOT_IN_TABLES",
    "WorkerDied",
    "all_tables_blocks",
    "execute_job",
    "expected_bytes",
    "failure_class",
    "plan_jobs",
    "row_key",
    "run_eval",
    "settings_hash",
]

RESULTS_NAME = "results.jsonl"
RUN_NAME = "run.json"
LOCK_NAME = ".eval.lock"
INFLIGHT_DIR = ".inflight"
KEY_FIELDS = ("sequence", "trial", "method", "noise")
Key = tuple[str, int, str, str]
_TRACEBACK_LINES = 12  # lines of a failure's traceback kept in its result line
_WORKER_CRASH_RETRIES = 1  # times a job whose worker died is run again
MAX_WORKERS = 256  # worker processes on one machine


def row_key(row: dict[str, Any]) -> Key:
    """The resume key ``(sequence, trial, method, noise)`` of a result line."""
    return (str(row["sequence"]), int(row["trial"]), str(row["method"]), str(row["noise"]))


# --------------------------------------------------------------------------- planning


@dataclass(frozen=True)
class Block:
    """A rectangle of the evaluation: these methods on these sequences at these noises."""

    sequences: tuple[str, ...]  # sequence names or object folders
    methods: tuple[str, ...]  # keys of METHODS
    noises: tuple[NoiseSetting, ...] = (NoiseSetting(),)  # flow noise (passive: none only)


#: Methods ``--all`` leaves out: ``learned-flow``, ``learned-rho`` and ``pwc-flow`` are in none of
#: Tables I-III (they compare our learned flows with DIS, docs/flow.md; pwc costs 3-10x
#: a DIS trial on a CPU); ``--methods learned-flow,pwc-flow`` runs them on the same
#: trials. The
#: ``without-*`` ablations (one addition beyond the paper off each) are 25 more NudgeSeg
#: runs per trial; ``benchmarks/bench_additions.py`` runs them.
NOT_IN_TABLES: tuple[str, ...] = ("learned-flow", "learned-rho", "pwc-flow", *ADDITION_METHODS)


def all_tables_blocks() -> tuple[Block, ...]:
    """``--all``: Tables I-II (every method but :data:`NOT_IN_TABLES` on the four
    sequences) and Table III.

    Table III is NudgeSeg with DIS and with oracle flow on ``grassmoss`` under each
    ε_M and ε_A of the paper; its "No Error" column is the first block's.
    """
    return (
        Block(TABLE_SEQUENCES, tuple(m for m in METHODS if m not in NOT_IN_TABLES)),
        Block(("grassmoss",), ("nudgeseg", "oracle-flow"), TABLE_III_NOISE[1:]),
    )


@dataclass(frozen=True)
class Job:
    """One simulated interaction and the methods scored on it (see module docstring)."""

    sequence: SequenceSpec  # which objects
    trial: int  # trial index; the seed is trial_seed(trial)
    noise: NoiseSetting  # flow noise of the active method(s)
    methods: tuple[str, ...]  # one active method, or nudgeseg and/or passive methods
    settings: EvalSettings  # shared by the whole run

    @property
    def seed(self) -> int:
        """The scene seed of this trial."""
        return trial_seed(self.trial)

    @property
    def keys(self) -> tuple[Key, ...]:
        """The result keys this job writes, one per method."""
        return tuple((self.sequence.name, self.trial, m, self.noise.key) for m in self.methods)

    @property
    def label(self) -> str:
        """A short file-name-safe name of the job."""
        return f"{_slug(self.sequence.name)}-t{self.trial:03d}-{self.noise.key}-" + "+".join(
            self.methods
        )


def _slug(name: str) -> str:
    base = Path(name).name if ("/" in name or name.startswith(".")) else name
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in base) or "sequence"


def trial_dir(sequence: str, trial: int, method: str, noise: str) -> str:
    """The folder of a trial's pictures, relative to the run folder."""
    suffix = "" if noise == "none" else f"@{noise}"
    return f"trials/{_slug(sequence)}/t{trial:03d}/{method}{suffix}"


def plan_jobs(
    blocks: Sequence[Block],
    *,
    trials: int | Sequence[int],
    settings: EvalSettings,
    done: Iterable[Key] = (),
) -> list[Job]:
    """The jobs still to run for ``blocks`` over ``trials``, skipping keys in ``done``.

    Raises
    ------
    ValueError
        On an unknown sequence or method, a YCB sequence without its folder, or no trial.
    """
    trial_list = list(range(trials)) if isinstance(trials, int) else [int(t) for t in trials]
    if not trial_list:
        raise ValueError(f"trials must be a positive count or a non-empty list, got {trials!r}")
    for t in trial_list:
        trial_seed(t)
    done_set = set(done)
    resolved: dict[str, SequenceSpec] = {}
    for b in blocks:
        for m in b.methods:
            if m not in METHODS:
                raise ValueError(f"unknown method {m!r}: choose from {list(METHODS)}")
        for s in b.sequences:
            if s not in resolved:
                resolved[s] = resolve_sequence(s, ycb_dir=settings.ycb_dir)
    # Merge blocks into one (sequence, noise) -> methods table, in first-seen order.
    wanted: dict[tuple[str, NoiseSetting], list[str]] = {}
    for b in blocks:
        for s in b.sequences:
            for n in b.noises:
                ms = wanted.setdefault((resolved[s].name, n), [])
                for m in b.methods:
                    if (n.is_zero or METHODS[m].uses_flow) and m not in ms:
                        ms.append(m)
    seq_by_name = {v.name: v for v in resolved.values()}
    jobs: list[Job] = []
    for t in trial_list:
        for (sname, noise), ms in wanted.items():
            todo = [m for m in ms if (sname, t, m, noise.key) not in done_set]
            passive = [m for m in todo if METHODS[m].kind == "passive"]
            seq = seq_by_name[sname]
            for m in todo:
                if METHODS[m].kind != "active" or (m == "nudgeseg" and passive):
                    continue
                jobs.append(Job(seq, t, noise, (m,), settings))
            if passive:
                head = ("nudgeseg",) if "nudgeseg" in todo else ()
                jobs.append(Job(seq, t, noise, head + tuple(passive), settings))
    # Scene by scene: all methods and flow noises of one trial's scene in a row, so that
    # a worker builds each scene once and runs the others from its copy (reuse_scene).
    order = {name: i for i, name in enumerate(seq_by_name)}
    jobs.sort(key=lambda j: (j.trial, order[j.sequence.name]))
    return jobs


# ------------------------------------------------------------------------- one job


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def settings_hash(settings: EvalSettings) -> str:
    """A short hash of ``settings.fingerprint()``, recorded in every result line so that a
    line can be matched to its settings even without ``run.json``."""
    text = json.dumps(io.to_jsonable(settings.fingerprint()), sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


#: Exceptions that say something about the machine, not about the trial: a rerun after
#: the cause is fixed may well succeed, so a restart runs these trials again by default.
ENVIRONMENT_ERRORS: tuple[type[BaseException], ...] = (OSError, MemoryError, BrokenProcessPool)


class WorkerDied(RuntimeError):
    """The worker process running a trial died (a crash in native code, a kill)."""


def failure_class(exc: BaseException) -> str:
    """``"environment"`` for an error of the machine (disk, memory, a dead worker), else
    ``"trial"`` (a property of the scene or method: a SceneFault after its retries, a
    ValueError of the method, a bug)."""
    if isinstance(exc, ENVIRONMENT_ERRORS + (WorkerDied,)):
        return "environment"
    return "trial"


def _row_failure_class(row: dict[str, Any]) -> str:
    """The failure class of an error line; older lines without one are classed by the
    exception name their ``error`` starts with."""
    if row.get("failure") in ("environment", "trial"):
        return str(row["failure"])
    name = str(row.get("error") or "").split(":", 1)[0].strip()
    exc = getattr(builtins, name, None)
    if isinstance(exc, type) and issubclass(exc, (OSError, MemoryError)):
        return "environment"
    return "trial"


def _row(job: Job, method: str) -> dict[str, Any]:
    return {
        "sequence": job.sequence.name,
        "trial": job.trial,
        "seed": job.seed,
        "method": method,
        "noise": job.noise.key,
        "eps_magnitude_pct": job.noise.eps_magnitude_pct,
        "eps_angle_deg": job.noise.eps_angle_deg,
        "kind": METHODS[method].kind,
        "objects_set": job.sequence.objects,
        "trial_dir": trial_dir(job.sequence.name, job.trial, method, job.noise.key),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "settings_hash": settings_hash(job.settings),
        # The worker's peak resident memory so far (simulator, renderer, perception).
        "peak_rss_mib": round(_peak_rss_mib(), 1),
    }


def _peak_rss_mib() -> float:
    """Peak resident memory of this process, MiB (``ru_maxrss`` is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _ok_row(job: Job, method: str, run: MethodRun) -> dict[str, Any]:
    s = run.scores
    row = _row(job, method)
    row.update(
        status="ok",
        iou=s.iou,
        dr50=s.dr50,
        dr75=s.dr75,
        iou_s=s.iou_s,
        nudges=run.nudges,
        seconds=run.seconds,
        objects=s.objects,
        segments=s.segments,
        metrics=s.to_dict(),
        error=None,
        traceback=None,
        finished_at=_now(),
    )
    row.update(run.extra)
    return row


def _error_row(
    job: Job, method: str, exc: BaseException, seconds: float, *, prefix: str = ""
) -> dict[str, Any]:
    row = _row(job, method)
    tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
    lines = "".join(tb).rstrip().splitlines()
    row.update(
        status="error",
        iou=None,
        dr50=None,
        dr75=None,
        iou_s=None,
        nudges=None,
        seconds=seconds,
        error=f"{prefix}{type(exc).__name__}: {exc}",
        failure=failure_class(exc),
        traceback="\n".join(lines[-_TRACEBACK_LINES:]),
        finished_at=_now(),
    )
    return row


def _fresh_dir(path: Path) -> Path:
    """``path`` emptied: a re-run trial must not keep pictures of an earlier attempt."""
    if path.is_dir():
        shutil.rmtree(path)
    return io.ensure_dir(path)


def _active_with_pictures(spec: Any, folder: Path) -> tuple[Any, str | None]:
    """Run an active trial that writes its pictures into ``folder``; the outcome and,
    if a picture could not be written, that error.

    ``run_trial`` writes its pictures after the scores are known and hands a failed
    write back as ``outcome.write_error``, so a full disk costs the pictures, never the
    result.
    """
    try:
        folder = _fresh_dir(folder)
    except OSError as exc:
        return run_trial(spec, reuse_scene=True), f"{type(exc).__name__}: {exc}"
    outcome = run_trial(spec, out=folder, step_pictures=False, reuse_scene=True)
    if outcome.write_error is not None:
        return outcome, outcome.write_error
    try:
        write_active_pictures(outcome, folder)
    except OSError as exc:
        return outcome, f"{type(exc).__name__}: {exc}"
    return outcome, None


def execute_job(job: Job, out: str | Path) -> list[dict[str, Any]]:
    """Run one job; write its pictures under ``out``; return its result lines.

    Failures of a method are caught and returned as error lines; if the interaction the
    passive methods need fails, each of them gets that error.
    """
    out = Path(out)
    rows: list[dict[str, Any]] = []
    base = base_spec(job.sequence, job.trial, job.settings, job.noise)
    passive = [m for m in job.methods if METHODS[m].kind == "passive"]
    shared = None  # the nudgeseg outcome the passive methods see
    shared_error: BaseException | None = None
    for m in job.methods:
        if METHODS[m].kind != "active":
            continue
        t0 = time.perf_counter()
        try:
            outcome, picture_error = _active_with_pictures(
                method_spec(m, base),
                out / trial_dir(job.sequence.name, job.trial, m, job.noise.key),
            )
            row = _ok_row(job, m, active_run(outcome))
            if picture_error is not None:
                row["picture_error"] = picture_error
            rows.append(row)
            if m == "nudgeseg":
                shared = outcome
        except Exception as exc:  # noqa: BLE001 - recorded, the run goes on
            rows.append(_error_row(job, m, exc, time.perf_counter() - t0))
            if m == "nudgeseg":
                shared_error = exc
    if not passive:
        return rows
    t0 = time.perf_counter()
    frames = None
    if shared_error is None:
        try:
            if shared is None:
                shared = run_trial(method_spec("nudgeseg", base), reuse_scene=True)
            frames = interaction_frames(shared)
        except Exception as exc:  # noqa: BLE001
            shared_error = exc
    if frames is None or shared is None:
        assert shared_error is not None
        prefix = "the nudgeseg interaction whose frames this method scores failed: "
        dt = time.perf_counter() - t0
        rows.extend(_error_row(job, m, shared_error, dt, prefix=prefix) for m in passive)
        return rows
    for m in passive:
        t1 = time.perf_counter()
        try:
            pr = run_passive(m, frames)
            picture_error = None
            try:
                folder = _fresh_dir(out / trial_dir(job.sequence.name, job.trial, m, job.noise.key))
                write_passive_pictures(m, frames, pr, folder)
            except OSError as exc:
                picture_error = f"{type(exc).__name__}: {exc}"
            extra = dict(pr.run.extra, count=len(shared.instances), robot=shared.spec.robot)
            row = _ok_row(job, m, dataclasses.replace(pr.run, extra=extra))
            if picture_error is not None:
                row["picture_error"] = picture_error
            rows.append(row)
        except Exception as exc:  # noqa: BLE001
            rows.append(_error_row(job, m, exc, time.perf_counter() - t1))
    return rows


def _pool_execute(job: Job, out: str) -> list[dict[str, Any]]:
    """Pool worker: :func:`execute_job` with an in-flight marker for crash detection."""
    marker = Path(out) / INFLIGHT_DIR / job.label
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(str(os.getpid()))
    try:
        return execute_job(job, out)
    finally:
        with contextlib.suppress(OSError):
            marker.unlink()


def _die_with_parent(parent: int) -> None:
    """End this worker when process ``parent`` ends, however it ends (even SIGKILL).

    Linux delivers SIGKILL on the parent's death (``PR_SET_PDEATHSIG``); elsewhere, and
    as a second line, a daemon thread polls the parent id. The parent's in-flight trials
    have no result line, so the next run simply runs them again.
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before the line above took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="nudgeseg-parent-watch", daemon=True).start()


def _pool_init(threads: int, parent: int | None = None) -> None:
    """Pool worker start-up: end with the parent; share the cores between workers
    instead of oversubscribing."""
    if parent is not None:
        _die_with_parent(parent)
    os.environ.setdefault("MUJOCO_GL", "egl")
    # torch (the learned flows) reads this when a trial first imports it
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    import cv2

    cv2.setNumThreads(threads)
    with contextlib.suppress(ImportError):
        from threadpoolctl import threadpool_limits

        threadpool_limits(threads)


def _ray_execute(job: Job) -> tuple[list[dict[str, Any]], dict[str, bytes]]:
    """Ray task: run the job in a temporary folder and return its lines and files."""
    with tempfile.TemporaryDirectory(prefix="nudgeseg-ray-") as tmp:
        rows = execute_job(job, tmp)
        files = {
            str(p.relative_to(tmp)): p.read_bytes() for p in Path(tmp).rglob("*") if p.is_file()
        }
    return rows, files


# ------------------------------------------------------------------- results file


class ResultsFile:
    """``results.jsonl``: append whole lines under a lock, read them back strictly.

    A line is accepted only whole: valid JSON, an object, the key fields of the right
    types and a status of ``ok`` or ``error``; anything else is counted in
    :attr:`skipped_lines` (its line numbers in :attr:`bad_lines`). A key is accepted
    once: a later line may only replace a failure (a retry), and a later line for a key
    that already succeeded is a duplicate, listed in :attr:`duplicates` and ignored
    (it used to override the real trial).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.skipped_lines = 0  # lines of the last read() that were not whole result lines
        self.bad_lines: list[int] = []  # their 1-based line numbers
        self.duplicates: list[int] = []  # line numbers of ignored repeats of a finished key

    def append(self, rows: Sequence[dict[str, Any]]) -> None:
        """Append ``rows`` as JSON lines (NaN as null): one write, flushed and fsync-ed."""
        if not rows:
            return
        data = "".join(
            json.dumps(io.to_jsonable(r), separators=(",", ":"), allow_nan=False) + "\n"
            for r in rows
        ).encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            size = os.fstat(fd).st_size
            if size:
                # A run killed inside a write leaves a partial last line: end it first so
                # the new lines stay parseable (the partial one is skipped on reading).
                with open(self.path, "rb") as f:
                    f.seek(size - 1)
                    if f.read(1) != b"\n":
                        data = b"\n" + data
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    @staticmethod
    def _whole(obj: Any) -> bool:
        if not isinstance(obj, dict):
            return False
        try:
            row_key(obj)
        except (ValueError, KeyError, TypeError):
            return False
        return (
            all(isinstance(obj[f], str) for f in ("sequence", "method", "noise"))
            and isinstance(obj["trial"], int)
            and not isinstance(obj["trial"], bool)
            and obj.get("status", "ok") in ("ok", "error")
        )

    def read(self) -> list[dict[str, Any]]:
        """Every whole line, in file order; other lines are counted and skipped."""
        self.skipped_lines = 0
        self.bad_lines = []
        self._numbers: list[int] = []
        if not self.path.is_file():
            return []
        rows: list[dict[str, Any]] = []
        with open(self.path, "rb") as f:
            for number, raw in enumerate(f, 1):
                line = raw.strip()
                if not line:
                    continue
                try:
                    obj = json.loads(line)
                except ValueError:
                    obj = None
                if not self._whole(obj):
                    self.skipped_lines += 1
                    self.bad_lines.append(number)
                    continue
                rows.append(obj)
                self._numbers.append(number)
        return rows

    def latest(self) -> dict[Key, dict[str, Any]]:
        """The accepted line of every key: the first success, else the newest failure."""
        self.duplicates = []
        out: dict[Key, dict[str, Any]] = {}
        rows = self.read()
        for r, number in zip(rows, self._numbers, strict=True):
            k = row_key(r)
            if k in out and out[k].get("status", "ok") == "ok":
                self.duplicates.append(number)
                continue
            out[k] = r
        return out

    def done_keys(self, *, retry_failed: bool = False) -> set[Key]:
        """Keys a restart skips: successes, and failures that were a property of the
        trial (not of the machine) unless ``retry_failed``."""
        done = set()
        for k, r in self.latest().items():
            if r.get("status", "ok") == "ok":
                done.add(k)
            elif not retry_failed and _row_failure_class(r) == "trial":
                done.add(k)
        return done

    def problems(self) -> list[str]:
        """One line per problem of the last :meth:`latest`: unreadable lines, duplicates."""
        out = []
        if self.bad_lines:
            shown = ", ".join(map(str, self.bad_lines[:5])) + (
                ", ..." if len(self.bad_lines) > 5 else ""
            )
            out.append(
                f"{self.path}: {len(self.bad_lines)} unreadable line(s) skipped (line {shown}); "
                "their trials count as not run"
            )
        if self.duplicates:
            shown = ", ".join(map(str, self.duplicates[:5])) + (
                ", ..." if len(self.duplicates) > 5 else ""
            )
            out.append(
                f"{self.path}: {len(self.duplicates)} repeated line(s) of an already finished "
                f"trial ignored (line {shown}); the first result of a trial counts"
            )
        return out


# ---------------------------------------------------------------------------- driver


@dataclass(frozen=True)
class EvalSummary:
    """What :func:`run_eval` did."""

    out: Path  # the run folder
    planned_keys: int  # result keys the request covers
    skipped_keys: int  # of those, already in results.jsonl
    jobs: int  # jobs run now
    written: int  # result lines written now
    failed: int  # of those, failures
    seconds: float  # wall-clock seconds of this call
    failed_before: int = 0  # planned keys that failed in an earlier run and were not rerun
    retried: int = 0  # planned keys that failed earlier (environment) and were rerun now
    problems: tuple[str, ...] = ()  # unreadable or repeated lines of results.jsonl

    @property
    def failed_total(self) -> int:
        """Planned keys whose accepted result is a failure after this call."""
        return self.failed + self.failed_before

    @property
    def exit_status(self) -> int:
        """0 if every planned key succeeded, 1 if any failed (the CLI's exit status)."""
        return 1 if self.failed_total else 0


@contextlib.contextmanager
def _run_lock(out: Path) -> Iterator[None]:
    fd = os.open(out / LOCK_NAME, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(
                f"another nudgeseg eval is writing to {out} (it holds {out / LOCK_NAME})"
            ) from None
        yield
    finally:
        os.close(fd)


def _check_rows_settings(out: Path, rows: Iterable[dict[str, Any]], settings: EvalSettings) -> None:
    """Refuse a folder whose result lines were written with other settings: the lines
    carry a hash of their settings, so this holds even when ``run.json`` is gone."""
    mine = settings_hash(settings)
    rows = list(rows)
    other = sorted({str(r["settings_hash"]) for r in rows if r.get("settings_hash")} - {mine})
    if other:
        raise ValueError(
            f"{out / RESULTS_NAME} holds results of other settings (settings hash "
            f"{', '.join(other[:3])}, these settings are {mine}); use another --out folder"
        )
    if rows and not (out / RUN_NAME).is_file() and not all(r.get("settings_hash") for r in rows):
        raise ValueError(
            f"{out / RUN_NAME} is missing and {out / RESULTS_NAME} has lines without a "
            "settings hash, so their settings are unknown; restore run.json or use another "
            "--out folder"
        )


def _check_run_json(
    out: Path, settings: EvalSettings, argv: Sequence[str] | None, *, record: bool = True
) -> None:
    """Refuse ``out`` if its ``run.json`` holds other settings (naming them); with
    ``record``, add this run's command line to it (or write it)."""
    path = out / RUN_NAME
    fp = io.to_jsonable(settings.fingerprint())
    entry = {"started_at": _now(), "argv": list(argv) if argv is not None else None}
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError as exc:
            raise ValueError(
                f"{path} is not valid JSON ({exc}); move it away to start over"
            ) from exc
        if not isinstance(old, dict) or not isinstance(old.get("settings"), dict):
            raise ValueError(f"{path} holds no settings; move it away to start over")
        differ = sorted(
            k for k in set(fp) | set(old.get("settings", {})) if fp.get(k) != old["settings"].get(k)
        )
        if differ:

            def short(v: Any) -> str:
                text = repr(v)
                return text if len(text) <= 60 else text[:57] + "..."

            shown = ", ".join(
                f"{k}: {short(old['settings'].get(k))} -> {short(fp.get(k))}" for k in differ[:4]
            )
            raise ValueError(
                f"{out} holds results of other settings ({shown}); use another --out folder"
            )
        if not record:
            return
        old.setdefault("runs", []).append(entry)
        old["settings_hash"] = settings_hash(settings)
        io.write_json(path, old)
    elif record:
        io.write_json(
            path, {"settings": fp, "settings_hash": settings_hash(settings), "runs": [entry]}
        )


def _expected_keys(
    blocks: Sequence[Block], trials: Sequence[int], settings: EvalSettings
) -> set[Key]:
    keys: set[Key] = set()
    for b in blocks:
        for s in b.sequences:
            name = resolve_sequence(s, ycb_dir=settings.ycb_dir).name
            for t in trials:
                for n in b.noises:
                    for m in b.methods:
                        if n.is_zero or METHODS[m].uses_flow:
                            keys.add((name, t, m, n.key))
    return keys


def _job_failed_rows(job: Job, exc: BaseException) -> list[dict[str, Any]]:
    return [_error_row(job, m, exc, 0.0) for m in job.methods]


#: Bytes a result line's trial folder takes per image pixel (measured at 800x600: a
#: nudgeseg trial's pictures are 3.7 MB, about 8 bytes a pixel).
BYTES_PER_PIXEL_PER_ROW = 12
_SLACK_BYTES = 64_000_000  # results.jsonl, run.json, the report


def expected_bytes(rows: int, settings: EvalSettings) -> int:
    """About how much disk ``rows`` result lines and their pictures need."""
    cam = settings.world.camera
    return rows * BYTES_PER_PIXEL_PER_ROW * cam.width * cam.height + _SLACK_BYTES


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """A SIGTERM ends the run like Ctrl-C does: workers are stopped, lines kept."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_eval(
    out: str | Path,
    blocks: Sequence[Block],
    *,
    trials: int | Sequence[int] = DEFAULT_TRIALS,
    settings: EvalSettings | None = None,
    workers: int = 1,
    ray_address: str | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    argv: Sequence[str] | None = None,
) -> EvalSummary:
    """Run every (sequence, trial, method, noise) of ``blocks`` not yet in ``out``.

    Parameters
    ----------
    out : str or Path
        The run folder (created if needed); see the module docstring for its layout.
    blocks : sequence of Block
        What to run; :func:`all_tables_blocks` is ``--all``.
    trials : int or sequence of int
        A count ``n`` (trials ``0 .. n-1``) or explicit trial indices.
    settings : EvalSettings, optional
        Camera, robot, budget and data shared by all methods; defaults to the paper's.
    workers : int
        Worker processes on this machine (1 = run here); on Ray, the CPUs a local Ray
        instance gets if this call starts one.
    ray_address : str, optional
        Run on Ray: a cluster address (``auto``, ``ray://host:10001``) or ``local`` for a
        local instance. An instance already initialised in this process is used as is.
    retry_failed : bool
        Run keys again whose newest line is a failure.
    progress : bool
        Show a progress bar with ETA on stderr.
    argv : sequence of str, optional
        The command line, recorded in ``run.json``.

    Returns
    -------
    EvalSummary

    Raises
    ------
    ValueError
        On bad input (unknown sequence or method, a missing folder, ``workers < 1``),
        another run writing to ``out``, or ``out`` holding results of other settings.
    """
    t_start = time.perf_counter()
    settings = settings or EvalSettings()
    if not 1 <= workers <= MAX_WORKERS:
        raise ValueError(f"workers must be in [1, {MAX_WORKERS}], got {workers}")
    if isinstance(trials, int) and not 1 <= trials <= MAX_TRIALS:
        raise ValueError(f"trials must be in [1, {MAX_TRIALS}], got {trials}")
    trial_list = list(range(trials)) if isinstance(trials, int) else [int(t) for t in trials]
    # Check the request (names, folders, trials, settings) before anything is created.
    settings.world.validate()
    plan_jobs(blocks, trials=trial_list, settings=settings)
    out_dir = Path(out)
    io.check_output_dir(out_dir, what="the run folder")
    results = ResultsFile(out_dir / RESULTS_NAME)
    if out_dir.is_dir():
        _check_run_json(out_dir, settings, argv, record=False)
        _check_rows_settings(out_dir, results.latest().values(), settings)
    out_dir = io.ensure_dir(out_dir)
    with _run_lock(out_dir):
        latest = results.latest()
        problems = tuple(results.problems())
        _check_rows_settings(out_dir, latest.values(), settings)
        done = results.done_keys(retry_failed=retry_failed)
        jobs = plan_jobs(blocks, trials=trial_list, settings=settings, done=done)
        expected = _expected_keys(blocks, trial_list, settings)
        total = sum(len(j.methods) for j in jobs)
        io.check_output_dir(
            out_dir, need_bytes=expected_bytes(total, settings), what="the run folder"
        )
        _check_run_json(out_dir, settings, argv)
        skipped = len(expected & done)
        earlier_failed = {k for k in expected if latest.get(k, {}).get("status") == "error"}
        failed_before = len(earlier_failed & done)
        retried = len(earlier_failed - done)
        counts = {"written": 0, "failed": 0}

        from tqdm import tqdm

        bar = tqdm(
            total=total,
            unit="trial",
            desc=f"nudgeseg eval -> {out_dir.name}",
            disable=not progress,
            dynamic_ncols=True,
            smoothing=0.05,
            file=sys.stderr,
        )

        def record(rows: list[dict[str, Any]]) -> None:
            results.append(rows)
            counts["written"] += len(rows)
            counts["failed"] += sum(r["status"] != "ok" for r in rows)
            bar.update(len(rows))
            bar.set_postfix(failed=counts["failed"], refresh=False)

        try:
            with _sigterm_as_interrupt():
                _dispatch(jobs, out_dir, ray_address, workers, record)
        finally:
            bar.close()
    return EvalSummary(
        out=out_dir,
        planned_keys=len(expected),
        skipped_keys=skipped,
        jobs=len(jobs),
        written=counts["written"],
        failed=counts["failed"],
        seconds=time.perf_counter() - t_start,
        failed_before=failed_before,
        retried=retried,
        problems=problems,
    )


def _dispatch(
    jobs: list[Job], out_dir: Path, ray_address: str | None, workers: int, record: Any
) -> None:
    if not jobs:
        return
    if ray_address is not None:
        _run_ray(jobs, out_dir, ray_address, workers, record)
    elif workers == 1:
        for job in jobs:
            record(execute_job(job, out_dir))
    else:
        _run_pool(jobs, out_dir, workers, record)


def _run_pool(jobs: list[Job], out: Path, workers: int, record: Any) -> None:
    import multiprocessing as mp

    threads = max(1, (os.cpu_count() or 1) // workers)
    crashes: dict[str, int] = {}
    queue = list(jobs)
    inflight = out / INFLIGHT_DIR
    if inflight.is_dir():
        shutil.rmtree(inflight)  # markers left by a run that was killed
    while queue:
        broken: list[Job] = []
        pool = ProcessPoolExecutor(
            max_workers=min(workers, len(queue)),
            mp_context=mp.get_context("spawn"),
            initializer=_pool_init,
            initargs=(threads, os.getpid()),
        )
        try:
            futures: dict[Future[list[dict[str, Any]]], Job] = {
                pool.submit(_pool_execute, job, str(out)): job for job in queue
            }
            queue = []
            for fut in as_completed(futures):
                job = futures[fut]
                try:
                    rows = fut.result()
                except BrokenProcessPool:
                    broken.append(job)
                    continue
                except Exception as exc:  # noqa: BLE001 - e.g. a job that cannot be pickled
                    rows = _job_failed_rows(job, exc)
                record(rows)
        except BaseException:
            # Ctrl-C, SIGTERM or an error here: stop the workers now instead of waiting
            # for their trials (which have no line yet and are simply run next time).
            _stop_pool(pool)
            raise
        pool.shutdown(wait=True)
        if not broken:
            break
        # Jobs whose marker is still there were running when a worker died.
        running = [j for j in broken if (inflight / j.label).exists()] or broken
        for j in broken:
            with contextlib.suppress(OSError):
                (inflight / j.label).unlink()
            if j in running:
                crashes[j.label] = crashes.get(j.label, 0) + 1
            if crashes.get(j.label, 0) > _WORKER_CRASH_RETRIES:
                died = WorkerDied(
                    f"the worker process died while running this trial "
                    f"({crashes[j.label]} times); see the run's stderr"
                )
                record(_job_failed_rows(j, died))
            else:
                queue.append(j)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Terminate a pool's workers and shut it down without waiting for running jobs."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(timeout=5)
            if p.is_alive():
                p.kill()


def _run_ray(jobs: list[Job], out: Path, address: str, workers: int, record: Any) -> None:
    try:
        import ray
    except ImportError as exc:
        raise ValueError(
            "--ray needs Ray: pip install 'ray[default]' (the same version on every node)"
        ) from exc
    if not ray.is_initialized():
        env = {"env_vars": {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}}
        if address == "local":
            ray.init(num_cpus=workers, runtime_env=env, include_dashboard=False)
        else:
            ray.init(address=address, runtime_env=env)
    task = ray.remote(num_cpus=1, max_retries=1)(_ray_execute)
    pending = {task.remote(job): job for job in jobs}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        ref = ready[0]
        job = pending.pop(ref)
        try:
            rows, files = ray.get(ref)
        except Exception as exc:  # noqa: BLE001 - task or worker failure, recorded
            record(_job_failed_rows(job, exc))
            continue
        for rel, data in files.items():
            dest = out / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(dest.name + ".part")
            tmp.write_bytes(data)
            os.replace(tmp, dest)
        record(rows)
