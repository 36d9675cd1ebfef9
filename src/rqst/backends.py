"""Where independent jobs run: this machine's processes (the default) or Ray tasks.

`Workers(backend, workers, ray_address)` is the one place that knows either. Sweeps,
experiments and Car Racing's episode collection hand it a module-level function and its
inputs (`each(fn, items)`) and take each job's result as it ends, whichever backend ran it:

    with Workers("ray", workers=4) as pool:          # a local Ray of 4 CPUs
        for i, result in pool.each(run_or_resume, configs):
            records[i] = result()                       # raises that job's error

A local pool is spawned processes, each pinned to its own share of the cores with
:data:`WORKER_XLA_FLAGS`; one worker runs the jobs in this process, in order. On Ray each
job is one task of one CPU, retried (`RAY_RETRIES`) when its worker dies, so a job must be
safe to start again: a run resumes from its label store, an episode is written whole.

Stopping (Ctrl-C, or SIGTERM through the command line) stops the workers too: a local
pool's queued jobs are cancelled and its running workers killed within a few seconds,
Ray's pending tasks cancelled; what finished jobs stored stays. A local worker ignores
Ctrl-C (its parent stops it) and exits by itself if its parent dies.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import functools
import multiprocessing as mp
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from rqst.errors import RqstError

Backend = Literal["local", "ray"]
BACKENDS: tuple[Backend, ...] = ("local", "ray")

RAY_RETRIES = 3
"""Times a job whose Ray worker died is started again."""

WORKER_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false"
"""XLA flags of a parallel worker (XLA aborts on an unknown flag, so each is a real one)."""


class BackendError(RqstError, ValueError):
    """A backend that cannot be used as asked; names the problem and the fix."""


@dataclass(frozen=True)
class WorkerOptions:
    """How many of a command's jobs run at once: `--workers`, one meaning everywhere."""

    workers: int = 0
    """Parallel processes, one job each, or the CPUs of a local Ray (0: one per core);
    never more than there are jobs."""


def worker_count(workers: int, jobs: int) -> int:
    """`--workers` as a number of processes for `jobs` jobs: 0 means one per core."""
    if workers < 0:
        raise BackendError(f"--workers must be 0 (one per core) or more, got {workers}.")
    return max(1, min(workers or len(available_cores()), jobs))


@dataclass(frozen=True)
class ExecutionOptions(WorkerOptions):
    """Where the jobs of a command run, and how many at once: `--backend`,
    `--ray-address` and `--workers`."""

    backend: Backend = "local"
    """This machine's processes, or one Ray task per run or episode (pip install
    'rqst[ray]'); a task whose Ray worker dies is retried and resumes."""
    ray_address: str | None = None
    """The Ray cluster to join with --backend ray (auto, HOST:PORT or ray://HOST:PORT;
    none starts a local Ray of --workers CPUs). Its workers must see the output
    directories (a shared filesystem)."""


class Workers:
    """The workers of one backend, as a context manager (it closes what it started).

    Args:
        backend: `local` or `ray`.
        workers: local processes (1: in this process), or the CPUs of the local Ray
            started when `ray_address` is None.
        ray_address: a running Ray cluster to join (`auto`, `HOST:PORT`, `ray://...`);
            its workers must see the files the jobs read and write.
        cache: JAX's persistent compilation cache shared by the workers, so a program
            compiled by one job is loaded by the next.

    Raises:
        BackendError: an unknown backend, fewer than one worker, an address without
            `--backend ray`, Ray not installed, or a cluster that does not answer (all
            before any job starts).
    """

    def __init__(
        self,
        backend: str = "local",
        workers: int = 1,
        ray_address: str | None = None,
        cache: Path | None = None,
    ) -> None:
        if backend not in BACKENDS:
            raise BackendError(f"Unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}.")
        if workers < 1:
            raise BackendError(f"--workers must be at least 1, got {workers}.")
        if ray_address is not None and backend != "ray":
            raise BackendError("--ray-address needs --backend ray.")
        self.backend, self.workers, self.cache = backend, workers, cache
        self._stack = contextlib.ExitStack()
        self._pool: cf.ProcessPoolExecutor | None = None
        self._ray: Any = None
        if backend == "ray":
            self._ray, started = connect_ray(ray_address, workers)
            if started:
                self._stack.callback(self._ray.shutdown)

    def describe(self) -> str:
        if self._ray is not None:
            cpus = int(self._ray.cluster_resources().get("CPU", 0))
            return f"Ray ({cpus} CPUs)"
        return f"{self.workers} local worker(s)"

    def each(
        self, fn: Callable[[Any], Any], items: Sequence[Any], *, name: str = "rqst-job"
    ) -> Iterator[tuple[int, Callable[[], Any]]]:
        """Runs `fn(item)` for every item; yields `(index, result)` as each job ends, where
        `result()` returns the job's value or raises its error. On Ray, `name` titles
        the worker processes (`ray::NAME`)."""
        if self._ray is not None:
            yield from _ray_each(self._ray, fn, items, name, self.cache)
        elif self.workers <= 1 or len(items) <= 1:
            for i, item in enumerate(items):
                yield i, functools.partial(fn, item)
        else:
            if self._pool is None:
                self._pool = self._stack.enter_context(worker_pool(self.workers, self.cache))
            futures = {self._pool.submit(fn, item): i for i, item in enumerate(items)}
            for future in cf.as_completed(futures):
                yield futures[future], future.result

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc: Any) -> None:
        # The exception, if any, reaches the pool: an interrupted pool is stopped, not
        # waited for.
        self._stack.__exit__(*exc)


def connect_ray(address: str | None, workers: int) -> tuple[Any, bool]:
    """The `ray` module, connected: to the cluster at `address`, or to a new local Ray
    with `workers` CPUs (as it is, if this process is connected already); and whether
    this call started that local Ray.

    Raises:
        BackendError: Ray is not installed (and how to install it), or the address
            cannot be reached within a few seconds.
    """
    try:
        import ray
    except ImportError:
        raise BackendError(
            "--backend ray needs Ray, which is an optional extra: pip install 'rqst[ray]' "
            "(or pip install ray)."
        ) from None
    if address not in (None, "auto"):
        _check_reachable(address)
    if ray.is_initialized():
        return ray, False
    # rqst sends nothing anywhere: Ray's usage statistics stay off unless asked for.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise BackendError(
            f"Cannot join a Ray cluster at {address!r}: {err}. Start one (`ray start "
            "--head`), give its address, or leave --ray-address out to start a local Ray."
        ) from None
    return ray, address is None


def _check_reachable(address: str, timeout_s: float = 3.0) -> None:
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise BackendError(f"--ray-address {address!r} is not HOST:PORT, ray://HOST:PORT or auto.")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise BackendError(
            f"No Ray cluster answers at {address!r} ({err.strerror or err}, within "
            f"{timeout_s:g} s); nothing was run or written. Check the address, or leave "
            "--ray-address out to start a local Ray."
        ) from None


def _ray_job(fn: Callable[[Any], Any], item: Any, cache: str | None) -> Any:
    """One job in a Ray worker (on the core it holds), sharing the compilation cache."""
    hold_one_core()
    if cache is not None:
        enable_compile_cache(Path(cache))
    return fn(item)


_HELD_CORE: list[Any] = []  # (core, the open lock file) of this worker process, once held


def hold_one_core() -> int | None:
    """Pins this process, every thread of it, to one core no other rqst worker on this
    machine holds, and keeps it for the process's life; returns that core (None where
    every core is held, or pinning is not possible here).

    A Ray task asks for one CPU, but Ray does not pin its workers, so XLA in each would
    size its thread pools by every core of the machine: N workers on N cores would run
    N × N threads. The local pool pins its workers at their start; a Ray worker pins
    itself at its first job, claiming its core by a lock file that the system releases
    when the process ends (a killed worker frees its core). Results do not change."""
    if _HELD_CORE:
        return int(_HELD_CORE[0][0])
    if not hasattr(os, "sched_setaffinity"):
        return None
    import fcntl
    import tempfile

    locks = Path(tempfile.gettempdir()) / f"rqst-cores-{os.getuid()}"
    locks.mkdir(exist_ok=True)
    for core in available_cores():
        handle = (locks / f"core{core}.lock").open("a")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        for thread in Path("/proc/self/task").iterdir():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(int(thread.name), {core})
        _HELD_CORE.append((core, handle))
        return core
    return None


def _ray_each(
    ray: Any, fn: Callable[[Any], Any], items: Sequence[Any], name: str, cache: Path | None
) -> Iterator[tuple[int, Callable[[], Any]]]:
    """Submits one Ray task per item; yields (index, result getter) as each ends."""
    task = ray.remote(_ray_job).options(
        name=name,
        num_cpus=1,
        max_retries=RAY_RETRIES,
        runtime_env={"env_vars": {"XLA_FLAGS": worker_xla_flags()}},
    )
    where = str(Path(cache).resolve()) if cache is not None else None
    refs = {task.remote(fn, item, where): i for i, item in enumerate(items)}
    pending = list(refs)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield refs[ref], functools.partial(ray.get, ref)
    finally:
        for ref in pending:  # the caller stopped early (Ctrl-C): stop the rest too
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)


def worker_xla_flags() -> str:
    """This process's XLA flags with :data:`WORKER_XLA_FLAGS` added: a worker's."""
    return f"{os.environ.get('XLA_FLAGS', '')} {WORKER_XLA_FLAGS}".strip()


def worker_core_sets(workers: int, cores: list[int] | None = None) -> list[list[int]]:
    """The cores each of `workers` parallel processes is pinned to: disjoint slices of the
    cores this process may use (shared round-robin when there are more workers than cores)."""
    cores = sorted(cores if cores is not None else available_cores())
    if workers >= len(cores):
        return [[cores[i % len(cores)]] for i in range(workers)]
    per = len(cores) // workers
    return [cores[i * per : (i + 1) * per] for i in range(workers)]


def available_cores() -> list[int]:
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def _pin_worker(slots: Any, cache: Path | None = None, parent: int | None = None) -> None:
    """Pool initialiser: pins this worker to its own cores before XLA starts its threads
    (XLA and BLAS size their thread pools by the cores a process may use), and points
    JAX's persistent compilation cache at `cache`. The worker ignores Ctrl-C (the
    terminal sends it to the whole process group; the parent stops its workers) and
    watches its parent (`parent`: the pool's process, named by it, since a parent killed
    before this runs has already been replaced), exiting when it is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid() if parent is None else parent
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()
    cores = slots.get()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, cores)
    if cache is not None:
        enable_compile_cache(cache)


def enable_compile_cache(path: Path, min_compile_time_s: float = 1.0) -> None:
    """Keeps compiled XLA programs that took at least `min_compile_time_s` to compile in
    `path`, so the runs of an experiment compile each program (the agent's episode
    runner, the fits, the synthesisers) once, not once per run. A compiled program is
    the same program: results do not change."""
    import jax

    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_time_s)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _exit_with_parent(parent: int, every_s: float = 1.0) -> None:
    """A worker's watch: ends the process once its parent `parent` is gone (it was
    killed), so no worker outlives the command that started it."""
    while os.getppid() == parent:
        time.sleep(every_s)
    os._exit(1)


def stop_pool(pool: cf.ProcessPoolExecutor, timeout_s: float = 5.0) -> None:
    """Stops `pool` now: its queued jobs are cancelled and its running workers terminated
    (killed after `timeout_s`); what their finished jobs stored stays."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        with contextlib.suppress(Exception):
            process.terminate()
    deadline = time.monotonic() + timeout_s
    for process in processes:
        with contextlib.suppress(Exception):
            process.join(max(0.0, deadline - time.monotonic()))
            if process.is_alive():
                process.kill()
                process.join(1.0)


@contextlib.contextmanager
def worker_pool(workers: int, cache: Path | None = None) -> Iterator[cf.ProcessPoolExecutor]:
    """A pool of `workers` spawned processes, each pinned to its own share of the cores,
    started with :data:`WORKER_XLA_FLAGS` and sharing the compilation cache `cache`. Left
    by an exception (Ctrl-C among them), the pool is stopped (`stop_pool`), not waited for."""
    ctx = mp.get_context("spawn")
    slots = ctx.Queue()
    for cores in worker_core_sets(workers):
        slots.put(cores)
    flags = os.environ.get("XLA_FLAGS")
    os.environ["XLA_FLAGS"] = worker_xla_flags()
    try:
        pool = cf.ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_pin_worker, initargs=(slots, cache, os.getpid())
        )
        try:
            yield pool
        except BaseException:
            stop_pool(pool)
            raise
        pool.shutdown(wait=True)
    finally:
        if flags is None:
            os.environ.pop("XLA_FLAGS", None)
        else:
            os.environ["XLA_FLAGS"] = flags


def worker_report(_: Any = None) -> dict[str, Any]:
    """What a worker process runs with: its cores, XLA flags, and a JAX computation's
    result (a worker whose XLA flags were invalid would have aborted instead)."""
    import jax.numpy as jnp

    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    return {
        "pid": os.getpid(),
        "cores": cores,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "jax_sum": float(jnp.ones(4).sum()),
    }
