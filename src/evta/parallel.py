"""Jobs in spawned worker processes that fail loudly.

``multiprocessing.Pool`` never notices a worker that dies without returning (killed, out of memory): the
parent waits forever for its result. ``concurrent.futures.ProcessPoolExecutor`` does notice and fails
every unfinished job; ``run_jobs`` turns that into a ``WorkerDied`` error that says what was running, so a
collection or training run stops with a message instead of hanging. Everything already written by the
jobs that finished stays on disk, and the commands that use this resume from it.

Workers are spawned, never forked: a forked child would inherit a live EGL context, torch's thread pool and
the parent's random state.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from typing import Any


class WorkerDied(RuntimeError):
    """A worker process ended without returning its job's result (killed, or out of memory)."""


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
                                      mp_context=mp.get_context("spawn"), initializer=initializer,
                                      initargs=initargs)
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
