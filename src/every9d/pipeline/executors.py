"""Where per-video and per-pair work runs: in-process, a local process pool, or Ray tasks.

Every executor has `run(fn, tasks) -> iterator of Outcome`, yielding each task's outcome as soon
as it completes (in completion order, not submission order) and keeping at most `max_in_flight`
tasks submitted, so that the driver can record each result in the workspace as it arrives: a crash
of the driver loses only the tasks in flight. `fn` must be a module-level function (it is pickled
by reference) taking one picklable task; an exception inside it becomes a failed Outcome carrying
the message, and the run goes on with the other tasks.
"""

from __future__ import annotations

import os
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from every9d.errors import Every9DError, InputError, require

EXECUTORS = ("local", "ray")
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


@dataclass
class Outcome:
    """The result of one task: `value` if ok, else `error` (one line)."""

    task: Any
    ok: bool
    value: Any = None
    error: str | None = None
    where: str | None = None  # the Ray executor: node, host and pid of the attempt that produced it


def describe_error(exc: BaseException) -> str:
    """One line: a user error's own message, else the type, message and the innermost frame."""
    if isinstance(exc, Every9DError):
        return str(exc)
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" (at {os.path.basename(tb[-1].filename)}:{tb[-1].lineno})" if tb else ""
    return f"{type(exc).__name__}: {exc}{where}".replace("\n", " ")


def safe_call(fn: Callable[[Any], Any], task: Any) -> tuple[bool, Any, str | None]:
    """Run fn(task) and return (ok, value, error) instead of raising."""
    try:
        return True, fn(task), None
    except Exception as exc:  # one item's failure must not stop the stage
        return False, None, describe_error(exc)


def _worker_init(threads: int, parent: int) -> None:
    """Runs in each pool worker before any task.

    Thread limits are set before any numeric library is imported there (N workers x all cores of
    BLAS/torch threads would oversubscribe the machine). A watchdog thread ends the worker when the
    driver is gone: a driver killed with SIGKILL cannot shut its pool down, and orphaned workers
    would keep computing (and keep the driver's stdout open).
    """
    import threading
    import time

    for var in _THREAD_VARS:
        os.environ.setdefault(var, str(threads))

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(0.5)

    threading.Thread(target=watch, name="every9d-parent-watchdog", daemon=True).start()


def _submit_up_to(limit: int, pending: dict, tasks: Iterator[Any], submit: Callable[[Any], Any]) -> bool:
    """Submit tasks until `limit` are in flight (`pending`: handle -> task); False once `tasks` is used up."""
    while len(pending) < limit:
        try:
            task = next(tasks)
        except StopIteration:
            return False
        pending[submit(task)] = task
    return True


class SerialExecutor:
    """Runs tasks one after the other in this process (workers=1; easiest to debug)."""

    name = "serial"
    workers = 1

    def run(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Outcome]:
        for task in tasks:
            ok, value, error = safe_call(fn, task)
            yield Outcome(task, ok, value, error)

    def close(self) -> None:
        pass


class ProcessExecutor:
    """A local pool of `workers` processes (spawned: no state inherited from the driver)."""

    name = "local"

    def __init__(self, workers: int, threads_per_worker: int = 1, max_in_flight: int | None = None):
        if workers < 1:
            raise InputError(f"--workers: expected a positive number, got {workers}")
        self.workers = workers
        self.threads_per_worker = threads_per_worker
        self.max_in_flight = max_in_flight or 2 * workers
        self._pool: Any = None  # the ProcessPoolExecutor, started on first use

    def _new_pool(self):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=mp.get_context("spawn"),
            initializer=_worker_init,
            initargs=(self.threads_per_worker, os.getpid()),
        )

    def run(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Outcome]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        if self._pool is None:
            self._pool = self._new_pool()
        pool = self._pool
        it = iter(tasks)
        pending: dict = {}
        more = True
        while True:
            if more:
                more = _submit_up_to(self.max_in_flight, pending, it, lambda task: pool.submit(safe_call, fn, task))
            if not pending:
                return
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                task = pending.pop(fut)
                try:
                    ok, value, error = fut.result()
                except BrokenProcessPool:
                    broken = True
                    ok, value, error = False, None, "worker process died (killed or out of memory)"
                yield Outcome(task, ok, value, error)
            if broken:  # every other in-flight task died with the pool: report them, start a fresh pool
                for fut, task in list(pending.items()):
                    yield Outcome(task, False, None, "worker process died (killed or out of memory)")
                pending.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                self._pool = pool = self._new_pool()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def _ray_call(fn: Callable[[Any], Any], task: Any, task_log: str | None) -> tuple[bool, Any, str | None, str]:
    """A Ray task: `safe_call` plus where it ran ("node <id> host <name> pid <pid>"), logged at its start."""
    import socket

    import ray

    where = f"node {ray.get_runtime_context().get_node_id()[:12]} host {socket.gethostname()} pid {os.getpid()}"
    _log_task(task_log, "start", task, where)
    ok, value, error = safe_call(fn, task)
    return ok, value, error, where


def _task_name(task: Any) -> str:
    return str(getattr(task, "video_id", None) or repr(task))[:200]


def _log_task(path: str | None, event: str, task: Any, where: str, ok: bool | None = None) -> None:
    """One JSON line per event in the task log (O_APPEND: lines from several processes do not interleave)."""
    if not path:
        return
    import json
    import time

    line = json.dumps({"event": event, "task": _task_name(task), "where": where, "ok": ok, "time": time.time()}) + "\n"
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


class RayExecutor:
    """Tasks on a Ray cluster: `address` None starts (or joins, via RAY_ADDRESS) a local Ray,
    "auto", "host:port" or "ray://host:port" joins an existing one. Workers must have every9d importable
    and see the workspace's artifact folder at the same path (a shared file system).

    A task whose worker or node dies (killed, out of memory, the node lost) is resubmitted by Ray up to
    `max_retries` times, on any node that has the resources; the workers are idempotent (their artifacts
    are written atomically and keyed by their inputs, so a retry finds what a dead attempt finished), so a
    retried run records exactly what an uninterrupted one would. An exception raised by the work itself is
    not retried: it is the item's failure (safe_call). `resources` (default: $EVERY9D_RAY_RESOURCES, a JSON
    object) are custom Ray resources each task needs, e.g. {"every9d": 1} to run only on the nodes that
    declare them. `task_log` (default: $EVERY9D_RAY_TASK_LOG) is a JSON-lines file where each attempt's
    start and each outcome are appended with the node, host and pid that ran it."""

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        cpus_per_task: float = 1.0,
        max_in_flight: int | None = None,
        init_kwargs: dict | None = None,
        max_retries: int = 3,
        resources: dict | None = None,
        task_log: str | None = None,
    ):
        self.ray = require("ray", "ray", "the Ray executor")
        if not self.ray.is_initialized():
            kwargs = {"log_to_driver": False, **(init_kwargs or {})}
            if address is None and not os.environ.get("RAY_ADDRESS"):
                kwargs.setdefault("include_dashboard", False)  # only when this process starts the runtime
            try:
                self.ray.init(address=address, **kwargs)
            except ConnectionError as exc:
                raise InputError(f"--address {address}: cannot connect to a Ray cluster ({exc})") from exc
        if resources is None and os.environ.get("EVERY9D_RAY_RESOURCES"):
            resources = _json_object(os.environ["EVERY9D_RAY_RESOURCES"], "EVERY9D_RAY_RESOURCES")
        self.resources = dict(resources or {})
        self.task_log = task_log if task_log is not None else os.environ.get("EVERY9D_RAY_TASK_LOG") or None
        self.cpus_per_task = cpus_per_task
        self.max_retries = int(max_retries)
        total = float(self.ray.cluster_resources().get("CPU", 1.0))
        self.workers = max(1, int(total // cpus_per_task))
        self.max_in_flight = max_in_flight or 2 * self.workers
        self._remote = self.ray.remote(
            num_cpus=cpus_per_task,
            max_retries=self.max_retries,
            retry_exceptions=False,
            resources=self.resources or None,
        )(_ray_call)

    def run(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Outcome]:
        ray = self.ray
        it = iter(tasks)
        pending: dict = {}
        more = True
        while True:
            if more:
                more = _submit_up_to(
                    self.max_in_flight, pending, it, lambda task: self._remote.remote(fn, task, self.task_log)
                )
            if not pending:
                return
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                task = pending.pop(ref)
                where = None
                try:
                    ok, value, error, where = ray.get(ref)
                except Exception as exc:  # retries used up (ray.exceptions.WorkerCrashedError, NodeDiedError...)
                    ok, value = False, None
                    error = f"Ray task failed after {self.max_retries} retries: {describe_error(exc)}"
                _log_task(self.task_log, "done", task, where or "unknown", ok)
                yield Outcome(task, ok, value, error, where)

    def close(self) -> None:
        pass  # the Ray runtime belongs to the caller (or to this process' lifetime)


def _json_object(text: str, what: str) -> dict:
    import json

    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f'{what}: not valid JSON ({exc.msg}); expected an object like {{"every9d": 1}}') from None
    if not isinstance(value, dict) or not all(isinstance(v, (int, float)) and v > 0 for v in value.values()):
        raise InputError(f'{what}: expected a JSON object of positive amounts, e.g. {{"every9d": 1}}, got {text!r}')
    return value


def make_executor(kind: str = "local", workers: int | None = None, address: str | None = None):
    """`kind` "local": serial if workers == 1 else a process pool (default: all cores);
    "ray": Ray tasks on the cluster at `address`."""
    if kind == "local":
        n = workers if workers is not None else (os.cpu_count() or 1)
        return SerialExecutor() if n == 1 else ProcessExecutor(n)
    if kind == "ray":
        return RayExecutor(address=address)
    raise InputError(f"--executor: expected one of {', '.join(EXECUTORS)}, got {kind!r}")
