"""Run independent tasks in worker processes or on a Ray cluster, with progress and ordered results.

Used for dataset shards, model training (and ensemble members), predictions, NLL and drives:
each task is a pure function of its arguments that writes its own output and returns a small
record, so the engine does not change the results. Two engines (``backend``):

* ``local``: spawned worker processes of this machine (``workers`` of them), or this process;
* ``ray``: tasks of a Ray cluster (:mod:`ppl_ood.ray_engine`), which needs no shared filesystem.

The engine of a call is its ``backend`` argument, else the one set by :func:`set_engine` (the
CLI's ``--backend``/``--ray-address``, an experiment's ``backend``), else ``local``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from tqdm.auto import tqdm

#: The engines of :func:`run_tasks`.
BACKENDS = ("local", "ray")

_ENGINE: dict[str, str | None] = {"backend": "local", "address": None}


def check_backend(backend: object, arg: str = "--backend") -> str:
    """Return ``backend`` if it is one of :data:`BACKENDS`, else raise naming ``arg``."""
    if backend not in BACKENDS:
        raise ValueError(f"{arg}: must be one of {list(BACKENDS)}, got {backend!r}")
    return str(backend)


def set_engine(backend: str = "local", address: str | None = None) -> None:
    """Set the engine of later :func:`run_tasks` calls in this process (``local`` resets).

    Args:
        backend: ``local`` or ``ray``.
        address: The Ray cluster (``HOST:PORT``, ``auto``); ``None`` starts a local Ray.
    """
    _ENGINE["backend"] = check_backend(backend)
    _ENGINE["address"] = address if backend == "ray" else None


def engine() -> tuple[str, str | None]:
    """The engine :func:`run_tasks` uses when its call names none: ``(backend, address)``."""
    return str(_ENGINE["backend"]), _ENGINE["address"]


def _die_with_parent() -> None:
    """Linux: have the kernel send this worker SIGTERM when the process that started it dies.

    Without it, a killed ``reproduce`` (SIGTERM, SIGKILL) leaves its workers running and
    writing into the run folder (seen on this project's machine); a rerun would then race them.
    """
    import ctypes
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM))  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - best effort only
        pass


def _init_worker(num_threads: int) -> None:
    _die_with_parent()
    # One BLAS/torch thread per worker: two processes that each spin two threads on a
    # two-core machine are 2-4x slower than one thread each (measured on this project's machines).
    os.environ["OMP_NUM_THREADS"] = str(num_threads)
    os.environ["MKL_NUM_THREADS"] = str(num_threads)
    try:  # torch is optional here: simulator workers never import it
        import sys

        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(num_threads)
    except Exception:  # pragma: no cover - best effort only
        pass


def run_tasks(
    fn: Callable[..., Any],
    tasks: Sequence[tuple],
    workers: int = 1,
    desc: str = "tasks",
    threads_per_worker: int = 1,
    progress: bool = True,
    on_result: Callable[[int, Any], None] | None = None,
    backend: str | None = None,
    address: str | None = None,
    num_gpus: float = 0,
) -> list[Any]:
    """Run ``fn(*task)`` for every task and return the results in task order.

    Args:
        fn: A picklable top-level function.
        tasks: One argument tuple per task.
        workers: Number of processes; ``1`` runs in this process (no pickling, easy debugging).
        desc: Label of the progress bar.
        threads_per_worker: torch/BLAS threads in each worker process.
        progress: Show a tqdm bar.
        on_result: Called in this process as ``on_result(index, result)`` as each task
            finishes (for example to update a manifest), in completion order; on Ray after
            the task's files are written here.
        backend: ``local`` or ``ray``; ``None`` for the engine of :func:`set_engine`.
        address: The Ray cluster with ``backend="ray"`` (else the :func:`set_engine` one).
        num_gpus: GPUs each task asks Ray for (a task on a GPU device); ignored locally.

    Returns:
        ``[fn(*t) for t in tasks]``, whatever order the tasks finished in.

    Raises:
        ValueError: If ``workers`` is not a positive integer.
    """
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: must be a positive integer, got {workers!r}")
    if backend is None:
        backend = _ENGINE["backend"]
    if address is None:
        address = _ENGINE["address"]
    check_backend(backend, "backend")
    results: list[Any] = [None] * len(tasks)
    bar = tqdm(total=len(tasks), desc=desc, disable=not progress, unit="task")
    try:
        if backend == "ray" and tasks:
            from ppl_ood.ray_engine import run_on_ray

            return run_on_ray(fn, tasks, address, bar, on_result, num_gpus=num_gpus)
        if workers == 1 or len(tasks) <= 1:
            for i, task in enumerate(tasks):
                results[i] = fn(*task)
                if on_result is not None:
                    on_result(i, results[i])
                bar.update(1)
            return results
        ctx = mp.get_context("spawn")  # no fork of a process that holds torch or pybullet state
        pool = ProcessPoolExecutor(
            max_workers=min(workers, len(tasks)),
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(threads_per_worker,),
        )
        try:
            futures = {pool.submit(fn, *task): i for i, task in enumerate(tasks)}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                if on_result is not None:
                    on_result(futures[fut], results[futures[fut]])
                bar.update(1)
        except BaseException:
            # An error or Ctrl-C: drop the queued tasks instead of waiting for all of them;
            # tasks already finished have written their own files and are kept.
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        return results
    finally:
        bar.close()


class Background:
    """``fn(*args)`` in one spawned worker process while this process goes on (a context).

    ``with Background(fn, *args) as job: ...; job.result()``; with ``enabled=False`` (one
    worker) ``result()`` runs it here instead. The worker is set up as :func:`run_tasks`'s are
    (one thread, dies with its parent); leaving the block waits for it.
    """

    def __init__(self, fn: Callable[..., Any], *args: Any, enabled: bool = True) -> None:
        self.fn, self.args, self.enabled = fn, args, enabled
        self._pool: ProcessPoolExecutor | None = None
        self._future = None

    def __enter__(self) -> Background:
        if self.enabled:
            self._pool = ProcessPoolExecutor(
                max_workers=1, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                initargs=(1,),
            )  # fmt: skip
            self._future = self._pool.submit(self.fn, *self.args)
        return self

    def result(self) -> Any:
        """The function's return value (its exception is raised here)."""
        if self._future is None:
            return self.fn(*self.args)
        return self._future.result()

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

