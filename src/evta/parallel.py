"""Jobs in spawned worker processes that fail loudly.

``multiprocessing.Pool`` never notices a worker that dies without returning (killed, out of memory): the
parent waits forever for its result. ``concurrent.futures.ProcessPoolExecutor`` does notice and fails
every unfinished job; ``run_jobs`` turns that into a ``WorkerDied`` error that says what was running, so a
collection or training run stops with a message instead of hanging. Everything already written by the
jobs that finished stays on disk, and the commands that use this resume from it.

Workers are spawned, never forked: a forked child would inherit a live EGL context, torch's thread pool and
the parent's random state. A worker whose parent process is gone (killed, or ended by a signal before it
could shut the pool down) exits on its own within about a second instead of idling forever.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from typing import Any


class WorkerDied(RuntimeError):
    """A worker process ended without returning its job's result (killed, or out of memory)."""


def exit_with_parent(parent_pid: int, interval: float = 1.0) -> None:
    """Make this process exit when ``parent_pid`` is no longer its parent (call it in a worker).

    A daemon thread polls the parent pid; once the parent has died the worker is reparented and the
    thread ends the process with ``os._exit`` (nothing of the worker's is left to save: its results go
    to the parent, which is gone).
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(interval)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _start_worker(parent_pid: int, initializer: Callable[..., None] | None, initargs: tuple) -> None:
    exit_with_parent(parent_pid)
    if initializer is not None:
        initializer(*initargs)


def run_jobs(fn: Callable[[Any], Any], jobs: Iterable[Any], workers: int, *, ordered: bool = False,
             initializer: Callable[..., None] | None = None, initargs: tuple = (),
             what: str = "jobs", describe: Callable[[Any], str] = repr) -> Iterator[Any]:
    """Yield ``fn(job)`` for every job, computed by ``workers`` spawned processes.

    Results come as they finish, or in job order with ``ordered=True``. An exception raised by ``fn``
    reaches the caller unchanged; a worker that dies raises ``WorkerDied`` naming ``what`` and a job that
    was still unfinished (as ``describe(job)`` puts it). Closing the generator early (the caller stopped
    or raised) cancels the jobs not yet started and waits for the running ones.
    """
    jobs = list(jobs)
    if not jobs:
        return
    executor = cf.ProcessPoolExecutor(max_workers=max(1, min(int(workers), len(jobs))),
                                      mp_context=mp.get_context("spawn"), initializer=_start_worker,
                                      initargs=(os.getpid(), initializer, initargs))
    try:
        futures = [executor.submit(fn, job) for job in jobs]
        job_of = dict(zip(futures, jobs))
        for future in (futures if ordered else cf.as_completed(futures)):
            try:
                result = future.result()
            except BrokenProcessPool as error:
                unfinished = sum(not f.done() or f.cancelled() or isinstance(f.exception(), BrokenProcessPool)
                                 for f in futures)
                raise WorkerDied(
                    f"a worker process ended abruptly (killed, or out of memory?) while running {what}: "
                    f"{unfinished} of {len(jobs)} unfinished, among them {describe(job_of[future])}; what "
                    "finished is kept, rerun the same command to resume") from error
            yield result
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
