"""Where independent pieces of training and evaluation run: in this process, or on Ray.

ES flies each generation's candidates and ``eval`` flies its episodes as *tasks*: a pure
function of a shared context (the scenario, the checkpoint bytes) and a small task (a
slice of candidates, a chunk of episodes with its own seed). An :class:`Executor` runs
``fn(shared, task)`` for every task and returns the results in task order; nothing else
about the run depends on which executor ran it, so the single-process run and a Ray run
of the same tasks give the same bits:

- :class:`LocalExecutor` calls ``fn`` in this process, one task after the other;
- :class:`RayExecutor` sends the tasks to Ray workers (``ray`` is imported only here, when
  one is made: it is the optional ``cluster`` extra). With no address it starts a local
  Ray runtime on loopback; with one it joins that cluster (``ray start --head`` on the
  head node, ``ray start --address`` on the others: ``deploy/RAY.md``).

What travels is data: checkpoints as safetensors bytes, scenarios as JSON, tensors as
numpy arrays; workers need swarmctl installed, not the driver's files. A worker keeps the
objects it built from a context (a loaded policy) across tasks, keyed by the context's
``key``, so a generation's tasks do not rebuild them.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any, Protocol, TypeVar

from policy.errors import PolicyError

__all__ = [
    "INSTALL_HINT",
    "ClusterError",
    "Executor",
    "LocalExecutor",
    "RayExecutor",
    "cached",
    "content_key",
    "make_executor",
    "split",
]

S = TypeVar("S")
T = TypeVar("T")
R = TypeVar("R")

INSTALL_HINT = "pip install 'swarmctl[cluster]'"


class ClusterError(PolicyError):
    """Ray is missing, cannot start or cannot be reached, or a Ray task failed."""


class Executor(Protocol):
    """Runs ``fn(shared, task)`` for every task; results in task order."""

    #: How many tasks run at once (the slices a generation is cut into).
    workers: int

    def map(
        self,
        fn: Callable[[S, T], R],
        shared: S,
        tasks: Sequence[T],
        *,
        on_done: Callable[[int], None] | None = None,
    ) -> list[R]:
        """``[fn(shared, t) for t in tasks]``; ``on_done(i)`` as task ``i`` finishes."""
        ...

    def close(self) -> None: ...


class LocalExecutor:
    """Every task in this process, in order (the single-process run)."""

    workers = 1

    def map(
        self,
        fn: Callable[[S, T], R],
        shared: S,
        tasks: Sequence[T],
        *,
        on_done: Callable[[int], None] | None = None,
    ) -> list[R]:
        out = []
        for i, task in enumerate(tasks):
            out.append(fn(shared, task))
            if on_done is not None:
                on_done(i)
        return out

    def close(self) -> None:
        pass

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ClusterError(
            f"Ray is not installed; install it with: {INSTALL_HINT} (or pip install ray) "
            f"[{exc}]"
        ) from exc
    return ray


def _run_on_worker(fn: Callable[[Any, Any], Any], shared: Any, task: Any, threads: int) -> Any:
    """What a Ray worker runs: the task with the torch thread count fixed."""
    import torch

    torch.set_num_threads(threads)
    return fn(shared, task)


class RayExecutor:
    """Tasks on Ray workers, one CPU (``threads`` torch threads) each.

    ``address=None`` starts a local runtime of ``workers`` CPUs (default: this machine's)
    listening on loopback only, without dashboard or usage reporting, its workers at this
    process's priority, and stops it on :meth:`close`; an address (``HOST:PORT`` of a
    head, or ``auto``) joins a running cluster and uses ``workers`` of its CPUs (default:
    all of them).
    """

    def __init__(
        self, address: str | None = None, *, workers: int | None = None, threads: int = 1
    ) -> None:
        if workers is not None and workers < 1:
            raise ClusterError(f"workers must be at least 1, got {workers}")
        if threads < 1:
            raise ClusterError(f"threads must be at least 1, got {threads}")
        # Nothing leaves the machine: no usage statistics, and a local runtime advertises
        # and binds the loopback address (Ray's own switch for single-machine runtimes,
        # read when Ray is first imported).
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        if address is None:
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
            # Ray starts its workers at nice 15; on a machine shared with other work they
            # would then fly slower than the single-process run does. Same priority here.
            os.environ.setdefault("RAY_worker_niceness", "0")
        ray = _import_ray()
        self._ray = ray
        self.threads = threads
        self._started = False
        quiet: dict[str, Any] = {"logging_level": logging.ERROR, "log_to_driver": False}
        try:
            if ray.is_initialized():
                pass  # a runtime this process joined already (tests, notebooks)
            elif address is None:
                cpus = (workers or os.cpu_count() or 1) * threads
                ray.init(num_cpus=cpus, include_dashboard=False, **quiet)
                self._started = True
            else:
                ray.init(address=address, **quiet)
        except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ValueError...
            where = "start a local Ray runtime" if address is None else f"reach Ray at {address}"
            raise ClusterError(f"cannot {where}: {exc}") from exc
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < threads:
            self.close()
            raise ClusterError(f"the Ray cluster has {cpus} CPUs, fewer than {threads} a task")
        self.workers = min(workers, cpus // threads) if workers else cpus // threads
        self._remote = ray.remote(num_cpus=threads, max_retries=0)(_run_on_worker)

    def map(
        self,
        fn: Callable[[S, T], R],
        shared: S,
        tasks: Sequence[T],
        *,
        on_done: Callable[[int], None] | None = None,
    ) -> list[R]:
        ray = self._ray
        ref = ray.put(shared)
        refs = [self._remote.remote(fn, ref, t, self.threads) for t in tasks]
        index = {r: i for i, r in enumerate(refs)}
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                ray.get(done)  # a failed task raises here, as soon as it fails
                if on_done is not None:
                    on_done(index[done[0]])
            return list(ray.get(refs))
        except ray.exceptions.RayTaskError as exc:
            for r in pending:
                ray.cancel(r)
            cause = getattr(exc, "cause", None)
            if isinstance(cause, Exception):
                raise cause from exc  # the worker's own error (a PolicyError, ...)
            raise ClusterError(f"a Ray task failed: {exc}") from exc
        except ray.exceptions.RayError as exc:  # a worker or node died, the cluster went
            raise ClusterError(f"a Ray task failed: {exc}") from exc

    def close(self) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()
        self._started = False

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_executor(
    ray: str | None, *, workers: int | None = None, threads: int = 1
) -> LocalExecutor | RayExecutor:
    """The executor the CLI's ``--ray [ADDRESS]`` asks for: ``None``: this process;
    ``"local"``: a local Ray runtime; anything else: the address of a Ray cluster."""
    if ray is None:
        return LocalExecutor()
    return RayExecutor(None if ray == "local" else ray, workers=workers, threads=threads)


def split(n: int, parts: int) -> list[tuple[int, int]]:
    """``[0, n)`` cut into ``min(parts, n)`` contiguous ranges whose sizes differ by at
    most one, larger first: ``split(33, 2) == [(0, 17), (17, 33)]``."""
    if n < 1 or parts < 1:
        raise ValueError(f"cannot split {n} into {parts} parts")
    parts = min(parts, n)
    size, extra = divmod(n, parts)
    out, start = [], 0
    for i in range(parts):
        stop = start + size + (i < extra)
        out.append((start, stop))
        start = stop
    return out


def content_key(*parts: bytes | str) -> str:
    """A digest of a context's contents: the key its worker-side objects are kept under."""
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode() if isinstance(p, str) else p)
        h.update(b"\0")
    return h.hexdigest()


_CACHE: OrderedDict[str, Any] = OrderedDict()
_CACHE_SIZE = 8


def cached(key: str, build: Callable[[], R]) -> R:
    """``build()`` once per ``key`` in this process (a worker keeps its last few)."""
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    value = build()
    _CACHE[key] = value
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return value
