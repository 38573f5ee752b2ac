"""ddn_rl.utils.jobs.run_jobs: results in the jobs' order from worker processes, failures named by job."""

from __future__ import annotations

import os
import time

import pytest

from ddn_rl.utils.jobs import JobError, available_cpus, run_jobs, start_pool


def slow_square(x: int, delay: float) -> tuple[int, int]:
    time.sleep(delay)
    return x * x, os.getpid()


def fail_on(x: int) -> int:
    if x == 2:
        raise ValueError(f"bad input {x}")
    return x


def die(x: int) -> int:
    if x == 1:
        time.sleep(0.5)  # the first job is done by then
        os._exit(3)  # a worker killed mid-job
    return x


WARMED = []


def warm() -> None:
    WARMED.append(os.getpid())


def warmed_pid(x: int) -> tuple[int, list]:
    time.sleep(0.2)  # both workers get a job
    return x, list(WARMED)


def test_a_started_pool_warms_every_worker_before_its_jobs():
    pool = start_pool(2, warm_up=warm)
    out = list(run_jobs(warmed_pid, [(0,), (1,), (2,), (3,)], workers=2, labels=list("abcd"), pool=pool))
    assert [x for x, _ in out] == [0, 1, 2, 3]
    assert all(len(seen) == 1 for _, seen in out) and len({seen[0] for _, seen in out}) == 2  # once in each of two workers
    assert WARMED == []  # not in this process
    assert pool._shutdown_thread  # run_jobs shut it down
    assert start_pool(1, warm_up=warm) is None  # one worker: the jobs run here
    pool = start_pool(2)
    assert list(run_jobs(fail_on, [(0,)], workers=1, labels=["a"], pool=pool)) == [0] and pool._shutdown_thread


def test_results_come_in_job_order_from_several_processes():
    # the first job is the slowest: later results are ready first but are handed back after it
    jobs = [(3, 0.6), (4, 0.0), (5, 0.0), (6, 0.0)]
    out = list(run_jobs(slow_square, jobs, workers=2, labels=[str(j[0]) for j in jobs]))
    assert [value for value, _ in out] == [9, 16, 25, 36]
    assert len({pid for _, pid in out}) == 2 and os.getpid() not in {pid for _, pid in out}
    here = list(run_jobs(slow_square, jobs, workers=1, labels=[str(j[0]) for j in jobs]))
    assert [v for v, _ in here] == [9, 16, 25, 36] and {pid for _, pid in here} == {os.getpid()}


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_job_is_named(workers):
    with pytest.raises(JobError, match=r"job T=3 seed=2 ddn failed: ValueError: bad input 2") as info:
        list(run_jobs(fail_on, [(0,), (1,), (2,), (3,)], workers=workers, labels=[f"T=3 seed={i} ddn" for i in range(4)]))
    assert isinstance(info.value.__cause__, ValueError) and info.value.label == "T=3 seed=2 ddn"


def test_a_dead_worker_is_reported_with_the_job():
    with pytest.raises(JobError, match=r"job second failed: its worker process died"):
        list(run_jobs(die, [(0,), (1,), (2,)], workers=2, labels=["first", "second", "third"]))


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="2 labels for 1 jobs"):
        list(run_jobs(fail_on, [(0,)], workers=2, labels=["a", "b"]))
    with pytest.raises(ValueError, match="module-level function"):
        list(run_jobs(lambda x: x, [(0,), (1,)], workers=2, labels=["a", "b"]))
    assert available_cpus() >= 1


def test_workers_end_when_the_parent_is_killed(tmp_path):
    """SIGKILL the process running run_jobs: its workers do not go on computing."""
    import signal
    import subprocess
    import sys

    pids = tmp_path / "pids"
    script = f"""
import os, time
from ddn_rl.utils.jobs import run_jobs
def work(i):
    with open({str(pids)!r}, "a") as f:
        f.write(f"{{os.getpid()}}\\n")
    time.sleep(60)
if __name__ == "__main__":
    list(run_jobs(work, [(0,), (1,)], workers=2, labels=["a", "b"]))
"""
    (tmp_path / "parent.py").write_text(script)
    proc = subprocess.Popen([sys.executable, str(tmp_path / "parent.py")], cwd=tmp_path, env={**os.environ})
    deadline = time.time() + 30
    while time.time() < deadline and (not pids.exists() or len(pids.read_text().split()) < 2):
        time.sleep(0.1)
    assert pids.exists(), "the workers did not start"
    workers = [int(p) for p in pids.read_text().split()]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    alive = workers
    while alive and time.time() < deadline:
        time.sleep(0.1)
        alive = [p for p in alive if os.path.exists(f"/proc/{p}") and "Z" not in open(f"/proc/{p}/stat").read().split()[2]]
    assert not alive
