"""The local executor: a process pool, one recording's stages per task, failures and crashes isolated.

* Processes are started with ``spawn`` (no fork of a driver that holds threads and open files) and die with the
  driver (Linux ``PR_SET_PDEATHSIG``): a killed run leaves no worker writing into the output behind it.
* Each worker runs its math libraries (OpenMP, MKL, OpenBLAS: torch, numpy) on one thread, as Ray does, and the
  records stage's sample threads on ``cores / workers``, so N workers do not oversubscribe the cores.
* A stage that raises is recorded by the task itself (:func:`~dynarend_data.pipeline.task.run_task`). A worker
  that *dies* (a signal, out of memory, a segfault in a decoder) breaks the pool: the tasks that were running are
  charged one attempt and rerun alone, each in a fresh one-process pool, up to ``max_retries`` more times (as Ray
  retries tasks whose worker died); tasks that had not started are rerun without charge. Since every stage writes
  atomically and resumes, a rerun continues where the dead worker stopped.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue as _queue
import signal
import sys
import threading
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from dynarend_data.formats.pipeline import RecordingRun
from dynarend_data.pipeline.plan import TaskSpec
from dynarend_data.pipeline.task import Event, failed_run, run_task

__all__ = ["LocalExecutor", "die_with_parent"]


def die_with_parent(parent: int) -> None:
    """Have the kernel SIGKILL this process when ``parent`` exits (Linux); exit now if it already has."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:
        os._exit(1)


def _init_worker(parent: int, threads: int) -> None:
    die_with_parent(parent)
    # One math-library thread per worker process, as Ray sets for its workers: parallelism comes from the pool.
    # (On the shared 2-core box torch's splatting took 23.5 s with 2 OpenMP threads and 3.4 s with 1.) The
    # records stage's sample threads (``threads``) release the GIL and are set per task.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    os.environ["DYNAREND_NO_PROGRESS"] = "1"


class LocalExecutor:
    """Run tasks in a pool of ``workers`` processes.

    Args:
        workers: processes.
        max_retries: reruns of a task whose worker process died.
        on_event: called in the driver with each stage's start and end :data:`~dynarend_data.pipeline.task.Event`
            (progress); ``on_done`` with each finished recording.
        on_done: called with each recording's run as it finishes.
        task_fn: the task function (tests substitute one that crashes); must be importable by name.
    """

    def __init__(
        self,
        workers: int,
        *,
        max_retries: int = 2,
        on_event: Callable[[Event], None] | None = None,
        on_done: Callable[[RecordingRun], None] | None = None,
        task_fn: Callable[[TaskSpec, Any], RecordingRun] = run_task,
    ) -> None:
        self.workers = max(1, workers)
        self.max_retries = max_retries
        self.on_event = on_event
        self.on_done = on_done
        self.task_fn = task_fn
        self._running: dict[str, str] = {}  # recording id -> stage it last started (from events)
        self._lock = threading.Lock()

    def _consume(self, q: Any, stop: threading.Event) -> None:
        while True:
            try:
                ev: Event = q.get(timeout=0.1)
            except _queue.Empty:
                if stop.is_set():
                    return
                continue
            except (EOFError, OSError):  # the manager went away
                return
            self._handle(ev)

    def _handle(self, ev: Event) -> None:
        """Record a task start and pass the event on."""
        with self._lock:
            if ev[0] == "start":
                self._running[ev[1]] = ev[2]
        if self.on_event is not None:
            self.on_event(ev)

    def _drain(self, q: Any) -> None:
        """Handle events still queued (the reader may lag behind a pool that just broke)."""
        while True:
            try:
                ev: Event = q.get_nowait()
            except (_queue.Empty, EOFError, OSError):
                return
            self._handle(ev)

    def run(self, tasks: list[TaskSpec]) -> list[RecordingRun]:
        """Run ``tasks``; return one run per task (in the order they finished)."""
        if not tasks:
            return []
        from multiprocessing.managers import SyncManager

        ctx = mp.get_context("spawn")
        manager = SyncManager(ctx=ctx)
        manager.start(die_with_parent, (os.getpid(),))  # a queue without a shared lock: a killed worker can't jam it
        q = manager.Queue()
        stop = threading.Event()
        reader = threading.Thread(target=self._consume, args=(q, stop), daemon=True, name="pipeline-events")
        reader.start()
        results: dict[str, RecordingRun] = {}
        attempts: Counter[str] = Counter()
        alone: set[str] = set()  # tasks whose worker died once run by themselves from then on
        try:
            todo = list(tasks)
            while todo:
                shared = [t for t in todo if t.id not in alone]
                batches = ([shared] if shared else []) + [[t] for t in todo if t.id in alone]
                todo = []
                for batch in batches:
                    todo += self._run_batch(batch, q, results, attempts, alone)
        finally:
            stop.set()
            reader.join(timeout=5)
            with contextlib.suppress(Exception):
                manager.shutdown()
        return [results[t.id] for t in tasks if t.id in results]

    def _run_batch(self, batch: list[TaskSpec], q: Any, results: dict[str, RecordingRun], attempts: Counter[str],
                   alone: set[str]) -> list[TaskSpec]:
        """Run one pool over ``batch``; return the tasks to run again (their worker died)."""
        ctx = mp.get_context("spawn")
        n = min(self.workers, len(batch))
        threads = max(1, (os.cpu_count() or 1) // n)
        with self._lock:
            self._running.clear()
        broken: list[TaskSpec] = []
        pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_init_worker,
                                   initargs=(os.getpid(), threads))
        interrupted = False
        try:
            futures = {pool.submit(self.task_fn, t, q): t for t in batch}
            for fut in as_completed(futures):
                t = futures[fut]
                try:
                    run = fut.result()
                except BrokenProcessPool:
                    broken.append(t)
                    continue
                except Exception as err:  # the task could not even be handed to a worker (e.g. pickling)
                    attempts[t.id] += 1
                    run = failed_run(t, f"the task could not start: {type(err).__name__}: {err}", attempts[t.id])
                else:
                    attempts[t.id] += 1
                    run = run.model_copy(update={"attempts": attempts[t.id]})
                results[t.id] = run
                if self.on_done is not None:
                    self.on_done(run)
        except BaseException as err:
            # Ctrl-C or SIGTERM reached the driver alone (``timeout -s INT``, ``kill PID``): waiting for the running
            # tasks hung the run (the workers go on, or sit on their pipe). Stop them now; what they were writing is
            # a temporary, collected by the next run, and every stage resumes.
            interrupted = not isinstance(err, Exception)
            if interrupted:
                procs = getattr(pool, "_processes", None) or {}  # pid -> Process (CPython's executor)
                for proc in list(procs.values()):
                    with contextlib.suppress(Exception):
                        proc.terminate()
            raise
        finally:
            pool.shutdown(wait=not interrupted, cancel_futures=True)
        if not broken:
            return []
        self._drain(q)
        with self._lock:
            running = {tid: stage for tid, stage in self._running.items() if tid not in results}
        charged = [t for t in broken if t.id in running] or broken  # nobody seen running: charge all (progress)
        again = [t for t in broken if t not in charged]
        for t in charged:
            attempts[t.id] += 1
            alone.add(t.id)
            if attempts[t.id] > self.max_retries:
                run = failed_run(t, f"the worker process died while running stage {running.get(t.id, '?')!r} of "
                                    f"{t.recording} ({attempts[t.id]} attempt(s); killed by a signal or crashed, e.g. "
                                    f"out of memory)", attempts[t.id], running.get(t.id))
                results[t.id] = run
                if self.on_done is not None:
                    self.on_done(run)
            else:
                again.append(t)
        return again
