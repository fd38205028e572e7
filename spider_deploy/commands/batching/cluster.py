"""Where the tasks run: a Ray cluster (local by default), or this process (``--no-ray``).

:class:`RayExecutor` starts a local Ray cluster sized for the machine (its usable cores,
the GPUs Ray finds, a 256 MiB object store, no dashboard: a 2-core machine without a GPU
copes) or connects to one (``address``: ``auto`` for the cluster ``ray start`` made on this
machine, ``ray://HOST:PORT`` for a remote one; every node needs spider-deploy installed and
the output folder at the same path). Each task (:func:`_task`) is one job, or one group of
jobs batched into one Warp launch, with ``num_cpus`` / ``num_gpus`` resources; Ray never
retries it (``max_retries=0``): a worker that dies (a segmentation fault, the memory
monitor) is reported by :meth:`RayExecutor.get` as :class:`TaskLost`, and the batch records
every job of the task as failed (``worker_died``) — the rerun retries them, each alone.

:class:`LocalExecutor` runs the tasks one after another in this process, with the same
interface: no isolation (a crash ends the batch), no start-up cost (the reference for Ray's
overhead).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from typing import Any

from spider_deploy.errors import ConfigError

__all__ = ["INSTALL_HINT", "LocalExecutor", "RayExecutor", "TaskLost", "import_ray", "usable_cores"]

INSTALL_HINT = "pip install 'spider-deploy[batch]'  (or: pip install 'ray==2.61.*')"
OBJECT_STORE_BYTES = 256 * 1024**2  # the local cluster's object store: records are small dicts


class TaskLost(Exception):
    """A task ended without its records: ``kind`` ``worker_died`` (the process or node was
    lost) or ``task_error`` (an exception outside the per-job handling), ``message``."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind
        self.message = message


def import_ray():
    """The ``ray`` module, or :class:`ConfigError` saying how to install it."""
    try:
        import ray
    except ImportError as err:
        raise ConfigError(f"spider-deploy batch runs on Ray, which is not installed: {INSTALL_HINT}; "
                          "or pass --no-ray to run the demos one after another in this process") from err
    return ray


def _task(jobs, hashes, attempts, settings, options, out_dir):
    """The Ray task: :func:`spider_deploy.commands.batching.work.run_task` with the task's GPUs."""
    import ray

    from spider_deploy.commands.batching.work import run_task

    return run_task(jobs, hashes, attempts, settings, options, out_dir, gpu_ids=ray.get_gpu_ids())


class RayExecutor:
    """Tasks on Ray (see the module docstring).

    Args:
        address: None (a local cluster), ``auto`` or ``ray://HOST:PORT``.
        num_cpus: the local cluster's CPUs (default: the usable cores).
        env: environment variables for the local cluster's workers (set before it starts).
        verbose: the workers' output to this terminal (``log_to_driver``).
    """

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, env: dict | None = None,
                 verbose: bool = False) -> None:
        ray = import_ray()
        self._ray = ray
        self.address = address
        t0 = time.perf_counter()
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        kw: dict[str, Any] = dict(log_to_driver=verbose, configure_logging=True,
                                  logging_level=logging.INFO if verbose else logging.WARNING)
        if address is None:
            for k, v in (env or {}).items():
                os.environ.setdefault(k, str(v))
            ray.init(num_cpus=num_cpus or usable_cores(), include_dashboard=False,
                     object_store_memory=OBJECT_STORE_BYTES, **kw)
        else:
            ray.init(address=address, **kw)
        self.start_s = time.perf_counter() - t0
        res = ray.cluster_resources()
        self.cpus = float(res.get("CPU", 0.0))
        self.gpus = float(res.get("GPU", 0.0))
        self.nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        self._remote = ray.remote(_task)

    def describe(self) -> str:
        where = "local Ray cluster" if self.address is None else f"Ray cluster {self.address}"
        return (f"{where}: {self.nodes} node(s), {self.cpus:g} CPU, {self.gpus:g} GPU "
                f"(started in {self.start_s:.1f} s)")

    def submit(self, args: tuple, *, num_cpus: float, num_gpus: float, name: str):
        return self._remote.options(num_cpus=num_cpus, num_gpus=num_gpus, max_retries=0,
                                    name=name[:100]).remote(*args)

    def wait(self, handles: Sequence, timeout: float) -> list:
        if not handles:
            return []
        ready, _ = self._ray.wait(list(handles), num_returns=1, timeout=timeout)
        return ready

    def get(self, handle) -> list[dict]:
        ex = self._ray.exceptions
        try:
            return self._ray.get(handle)
        except ex.RayTaskError as err:  # an exception escaped run_task (not a job's own failure)
            cause = getattr(err, "cause", None) or err
            raise TaskLost("task_error", f"{type(cause).__name__}: {cause}") from err
        except (ex.WorkerCrashedError, ex.NodeDiedError, ex.OutOfMemoryError, ex.LocalRayletDiedError,
                ex.TaskCancelledError, ex.RaySystemError, ex.ObjectLostError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise TaskLost("worker_died", f"{type(err).__name__}: {first}") from err

    def cancel(self, handles: Sequence) -> None:
        for h in handles:
            try:
                self._ray.cancel(h, force=True)
            except Exception:  # noqa: BLE001 - already finished or gone
                pass

    def close(self) -> None:
        self._ray.shutdown()


class LocalExecutor:
    """The tasks one after another in this process, when waited for (``--no-ray``)."""

    address = None
    start_s = 0.0
    cpus = float(os.cpu_count() or 1)
    gpus = 0.0
    nodes = 1

    def __init__(self) -> None:
        self._pending: dict[int, tuple] = {}
        self._done: dict[int, Any] = {}
        self._next = 0

    def describe(self) -> str:
        return "this process (--no-ray: one task after another, no isolation)"

    def submit(self, args: tuple, *, num_cpus: float, num_gpus: float, name: str) -> int:
        h = self._next
        self._next += 1
        self._pending[h] = args
        return h

    def wait(self, handles: Sequence, timeout: float) -> list:
        for h in handles:
            if h in self._done:
                return [h]
        for h in handles:
            if h in self._pending:
                from spider_deploy.commands.batching.work import run_task

                try:
                    self._done[h] = run_task(*self._pending.pop(h))
                except Exception as err:  # noqa: BLE001 - as Ray would report it
                    self._done[h] = TaskLost("task_error", f"{type(err).__name__}: {err}")
                return [h]
        return []

    def get(self, handle) -> list[dict]:
        res = self._done.pop(handle)
        if isinstance(res, TaskLost):
            raise res
        return res

    def cancel(self, handles: Sequence) -> None:
        for h in handles:
            self._pending.pop(h, None)

    def close(self) -> None:
        self._pending.clear()


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1
