"""Independent jobs in worker processes, their results handed back in the order the jobs were given.

:func:`run_jobs` calls ``fn(*args)`` for every job. With ``workers <= 1`` it runs them here, one after
another; otherwise in a pool of ``workers`` fresh (``spawn``) processes, several at a time, and still
yields the results in the jobs' order (a result waits until every earlier one has been yielded), so a
caller that gathers them builds exactly what the sequential loop builds. A job that raises stops the
run: the jobs not yet started are cancelled and a :class:`JobError` naming the job (its label) is raised
from the original exception; a worker that dies (killed, out of memory) is reported the same way. On
Linux the workers end with the process that started them, however it ends. :func:`start_pool` starts the
workers ahead of the jobs, each running a warm-up (its imports) while the caller prepares them.

``fn`` must be a module-level function. One defined in a script (``__main__``) or in a module loaded
from a file path (not importable by its name) is found again in the workers by its file.

Examples:
    >>> list(run_jobs(pow, [(2, 3), (3, 2)], workers=1, labels=["2**3", "3**2"]))
    [8, 9]
    >>> next(run_jobs(divmod, [(1, 0)], workers=1, labels=["1 / 0"]))
    Traceback (most recent call last):
    ...
    ddn_rl.utils.jobs.JobError: job 1 / 0 failed: ZeroDivisionError: integer division or modulo by zero
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import sys
from typing import Any, Callable, Iterator, Sequence

__all__ = ["JobError", "at_process_exit", "available_cpus", "run_jobs", "start_pool"]


class JobError(RuntimeError):
    """A job failed (its exception is the ``__cause__``); ``label`` names it."""

    def __init__(self, label: str, error: BaseException | str):
        detail = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
        super().__init__(f"job {label} failed: {detail}")
        self.label = label


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def at_process_exit(callback: Callable[[], None]) -> None:
    """Call ``callback`` when this process ends, a worker of :func:`run_jobs` included (those skip
    ``atexit``): e.g. drop what a job function keeps between jobs, so that the objects' resources
    (TorchRL buffers hold named semaphores) are released instead of reported leaked."""
    import multiprocessing.util

    multiprocessing.util.Finalize(None, callback, exitpriority=10)


class _FileFunction:
    """A picklable reference to ``fn`` that a spawned worker resolves by module name, else by its file."""

    def __init__(self, fn: Callable):
        self.module, self.name = fn.__module__, fn.__qualname__
        self.file = inspect.getfile(fn)
        if "." in self.name or self.name == "<lambda>":
            raise ValueError(f"run_jobs: {self.name!r} must be a module-level function (workers find it by name)")

    def resolve(self) -> Callable:
        module = None
        if self.module not in ("__main__", "__mp_main__"):
            try:
                module = importlib.import_module(self.module)
            except ImportError:
                module = None
        if module is None:  # a script, or a module loaded from its path: load the file (once per worker)
            alias = f"_ddn_rl_jobs_{abs(hash(self.file))}"
            module = sys.modules.get(alias)
            if module is None:
                spec = importlib.util.spec_from_file_location(alias, self.file)
                module = importlib.util.module_from_spec(spec)
                sys.modules[alias] = module
                spec.loader.exec_module(module)
        return getattr(module, self.name)


def _die_with_parent() -> None:
    """A worker's initializer: on Linux, end this worker when the process that started it dies (a run
    killed with SIGTERM or SIGKILL would otherwise leave its workers computing their jobs)."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
        if os.getppid() == 1:  # the parent died before the request took effect
            os._exit(1)


def _call(ref: _FileFunction, args: tuple) -> Any:
    return ref.resolve()(*args)


def _start_worker(warm_up: _FileFunction | None) -> None:
    _die_with_parent()
    if warm_up is not None:
        warm_up.resolve()()


def _started() -> None:
    """The task :func:`start_pool` gives each worker so that it is spawned at once."""


def start_pool(workers: int, warm_up: Callable[[], None] | None = None):
    """A pool of ``workers`` spawned processes, started now: each runs ``warm_up()`` (a module-level function,
    e.g. importing what the jobs need) while the caller goes on preparing them. Hand it to :func:`run_jobs`
    (``pool=``), which shuts it down; None for ``workers <= 1``."""
    if int(workers) <= 1:
        return None
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    ref = _FileFunction(warm_up) if warm_up is not None else None
    pool = ProcessPoolExecutor(max_workers=int(workers), mp_context=multiprocessing.get_context("spawn"),
                               initializer=_start_worker, initargs=(ref,))
    for _ in range(int(workers)):  # a worker is spawned per task submitted while none is idle
        pool.submit(_started)
    return pool


def run_jobs(fn: Callable, jobs: Sequence[tuple], *, workers: int, labels: Sequence[str], pool=None) -> Iterator[Any]:
    """Yield ``fn(*job)`` for each job, in the jobs' order, computed by ``workers`` processes (module doc).

    Args:
        fn: a module-level function; its arguments and result must pickle when ``workers > 1``.
        jobs: the argument tuples.
        workers: processes (``<= 1``: every job here, in order); never more than there are jobs.
        labels: one name per job, for errors.
        pool: a pool from :func:`start_pool` to run them in (``workers`` is then its size); shut down here.
    """
    jobs = [tuple(job) for job in jobs]
    labels = [str(label) for label in labels]
    if len(labels) != len(jobs):
        raise ValueError(f"run_jobs: {len(labels)} labels for {len(jobs)} jobs")
    workers = min(int(workers), len(jobs))
    if workers <= 1 and pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)
        pool = None
    if workers <= 1:
        for label, job in zip(labels, jobs):
            try:
                result = fn(*job)
            except Exception as err:
                raise JobError(label, err) from err
            yield result
        return

    from concurrent.futures.process import BrokenProcessPool

    ref = _FileFunction(fn)
    if pool is None:
        pool = start_pool(workers)
    done = 0
    try:
        futures = [pool.submit(_call, ref, job) for job in jobs]
        for label, future in zip(labels, futures):
            try:
                result = future.result()
            except BrokenProcessPool as err:
                raise JobError(label, "its worker process died (killed, or out of memory?)") from err
            except Exception as err:
                raise JobError(label, err) from err
            done += 1
            if done == len(jobs):  # every job has run: the workers exit while the caller uses the last result
                pool.shutdown(wait=False)  # (the caller may stop iterating after it; they are joined at exit)
            yield result
    finally:
        if done < len(jobs):  # a failure or an interrupted caller: cancel what has not started, stop what is running
            processes = list((getattr(pool, "_processes", None) or {}).values())  # this pool's own workers
            pool.shutdown(wait=False, cancel_futures=True)
            for process in processes:
                if process.is_alive():
                    process.terminate()
            for process in processes:
                process.join(timeout=10)
