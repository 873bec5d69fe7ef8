"""Spawned worker jobs: results, errors, and a worker that dies raising instead of hanging."""

from __future__ import annotations

import os
import signal
import threading

import pytest

from evta.parallel import WorkerDied, run_jobs

_STATE: dict[str, int] = {}


def _remember(value: int) -> None:
    _STATE["offset"] = value


def _square_plus_offset(x: int) -> int:
    return x * x + _STATE.get("offset", 0)


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError(f"job {x} is bad")
    return x


def _die_on_three(x: int) -> int:
    if x == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    return x


def _within(seconds: float, fn):
    """Run ``fn`` on a daemon thread; fail the test if it has not returned in time (a hang)."""
    out: dict[str, object] = {}

    def target():
        try:
            out["value"] = fn()
        except BaseException as error:  # noqa: BLE001 - handed back to the test
            out["error"] = error

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still waiting after {seconds} s: the parent hangs on a dead worker"
    return out


def test_results_ordered_or_as_they_finish_and_the_initializer_runs_in_every_worker():
    jobs = list(range(7))
    ordered = list(run_jobs(_square_plus_offset, jobs, 2, ordered=True, initializer=_remember, initargs=(100,)))
    assert ordered == [x * x + 100 for x in jobs]
    unordered = list(run_jobs(_square_plus_offset, jobs, 2))
    assert sorted(unordered) == [x * x for x in jobs]
    assert list(run_jobs(_square_plus_offset, [], 2)) == []


def test_an_exception_in_a_job_reaches_the_caller_unchanged():
    with pytest.raises(ValueError, match="job 3 is bad"):
        list(run_jobs(_fail_on_three, range(6), 2, ordered=True))


def test_a_worker_that_dies_raises_naming_the_work_instead_of_hanging():
    out = _within(120, lambda: list(run_jobs(_die_on_three, range(6), 2, what="collecting into runs/x",
                                             describe=lambda job: f"episode {job}")))
    error = out.get("error")
    assert isinstance(error, WorkerDied), out
    message = str(error)
    assert "collecting into runs/x" in message and "episode" in message and "rerun" in message


_ORPHAN_PARENT = """
import sys, time
from pathlib import Path
from evta.parallel import run_jobs

def job(path):
    import os
    Path(path).write_text(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    root = Path(sys.argv[1])
    list(run_jobs(job, [str(root / "w0"), str(root / "w1")], 2))
"""


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")  # exited, not yet reaped
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads process states from /proc")
def test_workers_exit_when_their_parent_is_killed(tmp_path):
    import subprocess
    import sys
    import time

    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_PARENT)
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path)])
    try:
        deadline = time.monotonic() + 60
        while not all((tmp_path / f"w{i}").exists() for i in range(2)):
            assert time.monotonic() < deadline and parent.poll() is None, "the workers never started"
            time.sleep(0.1)
        time.sleep(0.2)
        pids = [int((tmp_path / f"w{i}").read_text()) for i in range(2)]
        assert not any(_gone(pid) for pid in pids)
        parent.send_signal(signal.SIGTERM)  # the default action: no cleanup, the pool is never shut down
        parent.wait(10)
        deadline = time.monotonic() + 10
        while not all(_gone(pid) for pid in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert all(_gone(pid) for pid in pids), f"workers {pids} outlived their parent"
    finally:
        parent.kill()
        for path in tmp_path.glob("w*"):
            pid = int(path.read_text() or 0)
            if pid and not _gone(pid):
                os.kill(pid, signal.SIGKILL)
