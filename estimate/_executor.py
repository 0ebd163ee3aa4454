"""Where the estimate stage's per-chunk tasks run: in-process, a local process pool, or a
Dask distributed cluster (``slf-estimate --workers N``, ``--scheduler ADDRESS``).

A task is a module-level function and small, picklable arguments (file paths, chunk
numbers); the data it reads (photos, depth images, spilled samples) is in files that
every worker can open, so nothing large travels with it. :meth:`ChunkExecutor.map` keeps
at most two tasks per worker in flight and yields the results in chunk order, whatever
order they finish in, so the caller's assembly, and the result, do not depend on the
executor. A task that fails is named (its label and chunk) in the
:class:`~estimate._lumisphere.EstimateError` raised here; the tasks still queued are
cancelled.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import signal
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from ._lumisphere import EstimateError

__all__ = ["ChunkExecutor", "open_executor"]

# Seconds to wait for a Dask scheduler before giving up (nothing listening: fail fast).
CONNECT_TIMEOUT_S = 5


class ChunkExecutor:
    """Runs tasks in-process (``workers == 1``; also the base class)."""

    kind = "in-process"

    def __init__(self) -> None:
        self.workers = 1
        self.task_cpu_s: dict[str, float] = {}  # CPU seconds of the tasks, per label

    def describe(self) -> dict:
        """For ``report.json``: ``kind``, ``workers`` (and ``scheduler`` for Dask), and
        ``task_cpu_s``, the CPU seconds of the tasks per label (summed over workers:
        against a phase's wall time times the workers, it shows how busy they were)."""
        cpu = {k: round(v, 1) for k, v in self.task_cpu_s.items()}
        return {"kind": self.kind, "workers": int(self.workers), "task_cpu_s": cpu}

    def _add_cpu(self, label: str, seconds: float) -> None:
        self.task_cpu_s[label] = self.task_cpu_s.get(label, 0.0) + seconds

    def __enter__(self) -> ChunkExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the workers (again: nothing)."""

    def broadcast(self, fn: Callable) -> None:
        """``fn()`` once in every process that ran tasks and outlives :meth:`close`."""
        fn()

    def warm_up(self, module: str) -> None:
        """Start the workers and import ``module`` in each, without waiting."""

    # -- running tasks ------------------------------------------------------------------

    def map(
        self,
        fn: Callable,
        tasks: Sequence[tuple[int, tuple]],
        *,
        label: str,
    ) -> Iterator[Any]:
        """``fn(*args)`` for every ``(chunk, args)`` of ``tasks``, yielded in that order.

        Raises
        ------
        EstimateError
            ``"<label> chunk <c>: <the task's error>"`` (an :class:`EstimateError` raised
            by the task keeps its class).
        """
        for chunk, args in tasks:
            try:
                result, cpu = _timed(fn, *args)
            except Exception as exc:
                raise _named(exc, label, chunk) from exc
            self._add_cpu(label, cpu)
            yield result

    # Pools: submit, result, cancel of one task's future.
    def _submit(self, fn: Callable, args: tuple, key: str):  # pragma: no cover
        raise NotImplementedError

    def _result(self, future):  # pragma: no cover
        raise NotImplementedError

    def _cancel(self, futures: Iterable) -> None:  # pragma: no cover
        raise NotImplementedError

    def _map_pool(self, fn, tasks, label) -> Iterator[Any]:
        window = max(2 * int(self.workers), 1)
        run = uuid.uuid4().hex[:8]
        pending: deque = deque()
        queue = iter(tasks)
        try:
            while True:
                while len(pending) < window:
                    task = next(queue, None)
                    if task is None:
                        break
                    chunk, args = task
                    key = f"slf-{label.replace(' ', '-')}-{run}-{chunk:04d}"
                    pending.append((chunk, self._submit(_timed, (fn, *args), key)))
                if not pending:
                    return
                chunk, future = pending.popleft()
                try:
                    result, cpu = self._result(future)
                except Exception as exc:
                    raise _named(exc, label, chunk) from exc
                self._add_cpu(label, cpu)
                yield result
        finally:
            if pending:
                self._cancel(f for _, f in pending)


class _ProcessPool(ChunkExecutor):
    """A local ``concurrent.futures.ProcessPoolExecutor`` (spawned workers)."""

    kind = "process-pool"

    def __init__(self, workers: int) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # One BLAS thread per worker (see _cli.py); the spawned workers inherit the
        # environment, numpy reads it at import.
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        super().__init__()
        self.workers = int(workers)
        # spawn, not fork: the parent holds open3d's and OpenCV's thread pools.
        self._pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_exit_with_parent,
            initargs=(os.getpid(),),
        )

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def broadcast(self, fn):
        pass  # the pool's processes end with it

    def warm_up(self, module):
        # One task per worker: each submit to a busy pool spawns the next process.
        with _children_ignore_sigint():
            for _ in range(self.workers):
                self._pool.submit(_import, module)

    def map(self, fn, tasks, *, label):
        return self._map_pool(fn, tasks, label)

    def _submit(self, fn, args, key):
        with _children_ignore_sigint():  # a submit may spawn a worker
            return self._pool.submit(fn, *args)

    def _result(self, future):
        return future.result()

    def _cancel(self, futures):
        for f in futures:
            f.cancel()


class _Dask(ChunkExecutor):
    """A ``dask.distributed.Client`` connected to a running scheduler."""

    kind = "dask"

    def __init__(self, address: str) -> None:
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover (a dependency of the project)
            raise EstimateError(
                f"scheduler {address}: dask.distributed is not installed ({exc})"
            ) from None
        super().__init__()
        self.address = address
        try:
            self._client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise EstimateError(
                f"scheduler {address}: cannot connect to a Dask scheduler there ({exc})"
            ) from None
        self.workers = len(self._client.scheduler_info().get("workers", {}))
        if self.workers == 0:
            self._client.close()
            raise EstimateError(f"scheduler {address}: the scheduler has no workers")

    def describe(self) -> dict:
        return {**super().describe(), "scheduler": self.address}

    def close(self) -> None:
        self._client.close()

    def broadcast(self, fn):
        try:
            self._client.run(fn)
        except Exception:  # a worker gone: it holds nothing any more
            pass

    def warm_up(self, module):
        # A task pinned to each worker (kept referenced, or Dask would drop it).
        self._warm = [
            self._client.submit(_import, module, workers=[w], pure=False)
            for w in self._client.scheduler_info().get("workers", {})
        ]

    def map(self, fn, tasks, *, label):
        return self._map_pool(fn, tasks, label)

    def _submit(self, fn, args, key):
        return self._client.submit(fn, *args, key=key, pure=False)

    def _result(self, future):
        return future.result()

    def _cancel(self, futures):
        self._client.cancel(list(futures))


@contextlib.contextmanager
def _children_ignore_sigint():
    """SIGINT ignored while pool workers are spawned, so that they start ignoring it.

    The initializer (:func:`_exit_with_parent`) runs only after a spawned worker has
    imported the estimate's modules, some seconds; a Ctrl-C in that window reached the
    worker (a terminal signals the whole process group) and each printed a traceback of
    its import. An ignored signal stays ignored across the spawn's exec, and Python
    installs its KeyboardInterrupt handler only where SIGINT is at its default. A Ctrl-C
    during the spawn itself (milliseconds) is lost: pressing again stops the run.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _exit_with_parent(parent: int) -> None:
    """Pool worker initializer: end this worker when the estimate's process is gone (a
    killed parent never closes the task queue, whose both ends the worker holds), and
    leave Ctrl-C to the parent. A terminal sends SIGINT to its whole process group, and
    each worker printed its own KeyboardInterrupt traceback (76 lines for one Ctrl-C
    with two workers); the parent stops the pool and says so once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="slf-exit-with-parent", daemon=True).start()


def _timed(fn: Callable, *args):
    """``fn(*args)`` and the CPU seconds it took (of this thread: Dask runs tasks in
    threads)."""
    started = time.thread_time()
    result = fn(*args)
    return result, time.thread_time() - started


def _import(module: str) -> None:
    importlib.import_module(module)


def _named(exc: BaseException, label: str, chunk: int) -> EstimateError:
    """The task's error, prefixed with its label and chunk."""
    text = str(exc) if isinstance(exc, EstimateError) else f"{type(exc).__name__}: {exc}"
    message = f"{label} chunk {chunk}: {text}"
    if isinstance(exc, EstimateError):
        try:
            return type(exc)(message)
        except Exception:  # a subclass with another signature
            pass
    return EstimateError(message)


def open_executor(workers: int | None = None, scheduler: str | None = None) -> ChunkExecutor:
    """The executor of ``--workers`` / ``--scheduler``.

    Parameters
    ----------
    workers : int or None
        Local worker processes; None: ``os.cpu_count()``; 1: in-process, no pool.
    scheduler : str or None
        A Dask scheduler's address (``tcp://host:8786``); its workers must import this
        package and see the session folder at the same path.

    Raises
    ------
    EstimateError
        Bad ``workers``, both given, or no scheduler at ``scheduler`` (after
        ``CONNECT_TIMEOUT_S`` seconds).
    """
    if scheduler is not None:
        if workers is not None:
            raise EstimateError(
                "workers: not with a scheduler (the cluster's workers run the chunks)"
            )
        return _Dask(str(scheduler))
    if workers is None:
        workers = os.cpu_count() or 1
    if int(workers) != workers or workers < 1:
        raise EstimateError(f"workers: expected an integer >= 1, found {workers!r}")
    return ChunkExecutor() if workers == 1 else _ProcessPool(int(workers))
