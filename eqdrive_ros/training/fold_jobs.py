"""Cross-validation folds trained by several processes at once (``eqdrive-train --folds K
--jobs N``).

The model is small and its kernels scale poorly over threads, so folds side by side, one
thread each, use a small CPU better than one process of all its threads. The parent builds the feature cache and writes the run's
``cv.json`` first, so the children only load the cache and check the run; then it starts
``N`` children of the same command line, each with its share of the folds (``--fold k``,
``--threads``), logs each to ``OUT/logs/job<i>.log``, shows the epochs the folds have
finished, and fails with the log to read when a child fails. A stopped run continues as
before: the children skip finished folds and resume a fold in progress.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Sequence

from tqdm import tqdm

from eqdrive_ros.errors import UsageError

LOG = logging.getLogger(__name__)

POLL_S = 2.0  # how often the parent looks at the children and the folds' logs
PARENT_ENV = "EQDRIVE_FOLD_JOBS_PARENT"  # set in the children: the parent's pid
# options the parent sets for each child (with their value): stripped from the command line
CHILD_OPTIONS = ("--jobs", "--fold", "--threads")


@dataclass
class FoldJob:
    """One child process and the folds it trains."""

    folds: list[int]
    log: Path
    process: subprocess.Popen | None = None
    stream: IO[bytes] | None = None


def assign_folds(folds: Sequence[int], jobs: int) -> list[list[int]]:
    """Folds dealt round-robin to at most ``jobs`` jobs (no empty job)."""
    if jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {jobs}")
    shares = [list(folds[i::jobs]) for i in range(min(jobs, len(folds)))]
    return [s for s in shares if s]


def strip_options(argv: Sequence[str], options: Sequence[str] = CHILD_OPTIONS) -> list[str]:
    """``argv`` without ``options`` and their values (``--opt v`` and ``--opt=v``)."""
    out: list[str] = []
    skip = False
    for arg in argv:
        if skip:
            skip = False
            continue
        name = arg.split("=", 1)[0]
        if name in options:
            skip = "=" not in arg
            continue
        out.append(arg)
    return out


def child_command(argv: Sequence[str], folds: Sequence[int], threads: int) -> list[str]:
    """The command line of a child: the parent's, with its folds and threads."""
    cmd = [sys.executable, "-m", "eqdrive_ros.train", *strip_options(argv)]
    for k in folds:
        cmd += ["--fold", str(k)]
    cmd += ["--threads", str(threads), "--jobs", "1"]  # last wins, also over an abbreviated --job N
    if "--no-progress" not in cmd:
        cmd.append("--no-progress")  # a log file, not a terminal
    return cmd


def finished_epochs(out: Path, folds: Sequence[int], epochs: int) -> int:
    """Epochs the folds have finished so far (their ``log.jsonl`` lines; a finished fold
    counts ``epochs``)."""
    from eqdrive_ros.training.cross_validation import FINAL, fold_dir

    done = 0
    for k in folds:
        d = fold_dir(out, k)
        if (d / FINAL).exists():
            done += epochs
        elif (d / "log.jsonl").exists():
            done += min(epochs, sum(1 for line in (d / "log.jsonl").read_text().splitlines() if line.strip()))
    return done


def run_fold_jobs(argv: Sequence[str], out: Path, folds: Sequence[int], jobs: int, threads: int, epochs: int,
                  progress: bool = True) -> list[dict]:
    """Train ``folds`` in ``jobs`` child processes of ``threads`` threads each; returns the
    folds' summaries (``fold.json``). The first child that fails stops the others and
    raises :class:`UsageError` naming its log; an interrupt (Ctrl-C, SIGTERM) stops them
    all (each keeps its finished epochs: the same command resumes)."""
    from eqdrive_ros.training.cross_validation import fold_dir

    log_dir = out / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    work = [FoldJob(share, log_dir / f"job{i}.log") for i, share in enumerate(assign_folds(folds, jobs))]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
           PARENT_ENV: str(os.getpid())}
    bar = tqdm(total=len(folds) * epochs, desc="cross-validation", unit="epoch", disable=not progress)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    failed: FoldJob | None = None
    try:
        for i, job in enumerate(work):
            job.stream = open(job.log, "ab")
            job.process = subprocess.Popen(child_command(argv, job.folds, threads), stdout=job.stream,
                                           stderr=subprocess.STDOUT, env=env)
            LOG.info("job %d (pid %d): fold(s) %s, %d thread(s); log %s", i, job.process.pid, job.folds, threads,
                     job.log)
        while failed is None and any(j.process is not None and j.process.poll() is None for j in work):
            time.sleep(POLL_S)
            bar.update(finished_epochs(out, folds, epochs) - bar.n)
            failed = next((j for j in work if j.process is not None and j.process.poll() not in (None, 0)), None)
        failed = failed or next((j for j in work if j.process is not None and j.process.returncode != 0), None)
        bar.update(finished_epochs(out, folds, epochs) - bar.n)
    finally:
        signal.signal(signal.SIGTERM, previous)
        _stop(work)  # no-op for children that ended; the others stop (failure, interrupt, error)
        bar.close()
        for job in work:
            if job.stream is not None:
                job.stream.close()
    if failed is not None:
        assert failed.process is not None
        raise UsageError(f"the job training fold(s) {failed.folds} failed (exit {failed.process.returncode}); "
                         f"its log: {failed.log}\n  last line: {_last_line(failed.log)}")
    return [json.loads((fold_dir(out, k) / "fold.json").read_text()) for k in folds]


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def follow_parent() -> None:
    """In a child (``PARENT_ENV`` set): end with SIGTERM when the parent dies (Linux's
    PR_SET_PDEATHSIG), so a killed parent leaves no fold that a restart would train twice."""
    parent = os.environ.get(PARENT_ENV)
    if not parent:
        return
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # not Linux: the parent's own interrupt handling still stops us
        pass
    signal.signal(signal.SIGTERM, _raise_interrupt)
    if os.getppid() != int(parent):  # the parent died before the line above
        raise KeyboardInterrupt("the parent process has ended")


def _stop(work: Sequence[FoldJob], grace_s: float = 30.0) -> None:
    """Stop the children still running: they may already be ending (a Ctrl-C reaches the
    whole process group), so wait a moment before SIGINT, then SIGKILL after ``grace_s``."""
    running = [j.process for j in work if j.process is not None and j.process.poll() is None]
    deadline = time.monotonic() + 2.0
    while running and time.monotonic() < deadline:
        time.sleep(0.1)
        running = [p for p in running if p.poll() is None]
    for proc in running:
        proc.send_signal(signal.SIGINT)
    for proc in running:
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _last_line(path: Path) -> str:
    lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    return lines[-1] if lines else "(empty)"
