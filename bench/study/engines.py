"""Where the runs of a study execute: this process, a local pool of worker processes, or Dask.

Every engine takes task dicts (RunSpec.task() plus ``backend`` and ``conflicts``) and calls
``on_result(result)`` in this process for each one, in completion order; the result of a run
that did not come back (past its time limit, or its worker died) is made here (status
``timeout`` or ``crashed``). Rows are the same whichever engine ran them, apart from timings,
``worker`` and ``workers``.

* :class:`InProcess` (``--workers 0``): one run after another in this process; the time limit is
  checked between steps only (a hung solve is not ended).
* :class:`LocalPool` (``--workers N``, default one per core): N worker processes (fork start
  method, so backends registered in this process are seen; BLAS/OpenMP threads pinned to 1),
  one run at a time each, the compiled problems of a worker cached by structure. A run past its
  time limit is ended between steps by the worker; one that does not return by
  ``hard_deadline`` is ended by killing its worker, which is replaced. A backend whose record
  declares ``process_conflicts`` never shares a worker process with another backend naming one of
  the same libraries: such a worker is retired and a fresh one started.
* :class:`DaskEngine` (``--dask ADDRESS`` or ``--dask local``: a LocalCluster with one
  single-threaded worker process per core): as many runs in flight as the cluster has threads;
  a run not back by its hard deadline is cancelled and its worker restarted (through its nanny).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import time
from collections import deque
from multiprocessing.connection import wait as wait_conns
from typing import Callable

from bench.study.worker import execute, pin_threads

OnResult = Callable[[dict], None]


def hard_deadline(limit_s: float) -> float:
    """Seconds after which a run that has not returned is ended from outside (its worker killed)."""
    return 1.1 * limit_s + 2.0


def core_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _synthetic(task: dict, status: str, message: str, worker: str, started: float) -> dict:
    now = time.time()
    return {"run_key": task["run_key"], "status": status, "message": message, "rows": None, "worker": worker,
            "started_at": started, "finished_at": now, "wall_s": now - started}


class InProcess:
    name = "in-process"
    workers = 1

    def run(self, tasks: list[dict], on_result: OnResult) -> None:
        for task in tasks:
            on_result(execute(task))

    def close(self) -> None:
        pass


def _die_with_parent() -> None:
    """Linux: this worker gets SIGKILL when the study process dies (even by SIGKILL), never outliving it."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_main(conn) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it ends the workers
    _die_with_parent()
    import warnings

    # numpy's overflow warnings inside a diverging backend would interleave with the progress bar; the
    # run's statuses record what went wrong.
    warnings.filterwarnings("ignore", category=RuntimeWarning)
    pin_threads()
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        conn.send(execute(task))


class _Worker:
    def __init__(self, ctx, index: int) -> None:
        parent, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child,), daemon=True, name=f"mompc-study-{index}")
        self.proc.start()
        child.close()
        self.conn = parent
        self.task: dict | None = None
        self.sent = 0.0
        self.loaded: dict[str, frozenset] = {}  # backend -> the native libraries it declares as conflicting

    @property
    def label(self) -> str:
        return f"{os.uname().nodename}:{self.proc.pid}"

    def compatible(self, task: dict) -> bool:
        mine = frozenset(task.get("conflicts") or ())
        return not mine or not any(b != task.get("backend") and libs & mine for b, libs in self.loaded.items())

    def send(self, task: dict) -> None:
        self.task, self.sent = task, time.time()
        if task.get("conflicts"):
            self.loaded[task["backend"]] = frozenset(task["conflicts"])
        self.conn.send(task)

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5)
        self.conn.close()

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (OSError, BrokenPipeError):
            pass
        self.proc.join(2)
        if self.proc.is_alive():
            self.kill()
        else:
            self.conn.close()


class LocalPool:
    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = max(1, workers or core_count())
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        self.ctx = mp.get_context(method)
        self.pool: list[_Worker] = []
        self._started = 0

    def _spawn(self) -> _Worker:
        self._started += 1
        w = _Worker(self.ctx, self._started)
        self.pool.append(w)
        return w

    def _replace(self, w: _Worker) -> None:
        w.kill()
        self.pool.remove(w)
        self._spawn()

    def run(self, tasks: list[dict], on_result: OnResult) -> None:
        queue = deque(tasks)
        while len(self.pool) < min(self.workers, max(1, len(tasks))):
            self._spawn()
        while queue or any(w.task for w in self.pool):
            for w in [w for w in self.pool if w.task is None]:
                if not queue:
                    break
                task = next((t for t in queue if w.compatible(t)), None)
                if task is None:  # every queued run clashes with what this worker has loaded: a fresh one
                    self._replace(w)
                    continue
                queue.remove(task)
                w.send(task)
            busy = [w for w in self.pool if w.task is not None]
            if not busy:
                continue
            now = time.time()
            nearest = min(w.sent + hard_deadline(w.task["time_limit_s"]) for w in busy)
            ready = wait_conns([w.conn for w in busy], timeout=max(0.0, min(1.0, nearest - now)))
            for w in busy:
                if w.conn in ready:
                    try:
                        result = w.conn.recv()
                    except (EOFError, OSError):
                        code = w.proc.exitcode if not w.proc.is_alive() else None
                        result = _synthetic(w.task, "crashed", f"worker process died (exit code {code})",
                                            w.label, w.sent)
                        self._replace(w)
                        w.task = None
                        on_result(result)
                        continue
                    w.task = None
                    on_result(result)
                elif time.time() - w.sent > hard_deadline(w.task["time_limit_s"]):
                    task = w.task
                    result = _synthetic(task, "timeout", f"past the time limit of {task['time_limit_s']:g} s: "
                                        "the run did not return and its worker was replaced", w.label, w.sent)
                    self._replace(w)
                    on_result(result)

    def close(self) -> None:
        for w in self.pool:
            if w.task is not None:
                w.kill()
            else:
                w.stop()
        self.pool.clear()


class DaskEngine:
    name = "dask"

    def __init__(self, address: str, workers: int | None = None) -> None:
        from distributed import Client, LocalCluster

        self.cluster = None
        if address == "local":
            self.cluster = LocalCluster(n_workers=max(1, workers or core_count()), threads_per_worker=1,
                                        processes=True, dashboard_address=None, silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
        else:
            self.client = Client(address, timeout=30)
            self.client.wait_for_workers(1, timeout=120)
        self.workers = max(1, sum(self.client.nthreads().values()))

    def run(self, tasks: list[dict], on_result: OnResult) -> None:
        from distributed import wait

        queue = deque(tasks)
        flight: dict = {}  # future -> (task, submitted at)
        while queue or flight:
            window = max(1, sum(self.client.nthreads().values()))
            while queue and len(flight) < window:
                task = queue.popleft()
                fut = self.client.submit(execute, task, key=f"mompc-run-{task['run_key']}-{time.time_ns()}", pure=False)
                flight[fut] = (task, time.time())
            try:
                done, _ = wait(list(flight), timeout=1.0, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done = set()
            for fut in done:
                task, sent = flight.pop(fut)
                if fut.status == "finished":
                    on_result(fut.result())
                else:
                    try:
                        exc = fut.exception(timeout=5)
                    except Exception as e:  # noqa: BLE001
                        exc = e
                    on_result(_synthetic(task, "crashed", f"dask: {type(exc).__name__}: {exc}"[:500], "dask", sent))
            now = time.time()
            for fut, (task, sent) in list(flight.items()):
                if now - sent > hard_deadline(task["time_limit_s"]):
                    where = [addr for addr, keys in self.client.processing().items() if fut.key in keys]
                    flight.pop(fut)
                    self.client.cancel(fut)
                    if where:
                        try:
                            self.client.restart_workers(where, timeout=60, raise_for_error=False)
                        except Exception:  # noqa: BLE001 - a worker without a nanny stays; the run is still recorded
                            pass
                    on_result(_synthetic(task, "timeout", f"past the time limit of {task['time_limit_s']:g} s: "
                                         "cancelled and its dask worker restarted", ",".join(where) or "dask", sent))

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


def make_engine(workers: int | None, dask: str | None):
    if dask:
        return DaskEngine(dask, workers)
    if workers == 0:
        return InProcess()
    return LocalPool(workers)


__all__ = ["DaskEngine", "InProcess", "LocalPool", "core_count", "hard_deadline", "make_engine", "pin_threads"]
