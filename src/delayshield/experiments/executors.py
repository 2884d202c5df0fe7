"""Where sweep rollouts run: in this process, in local worker processes or on Dask.

Also the two guards of a running sweep:

* :func:`output_lock`, an exclusive ``flock`` on ``DIR/.delayshield.lock`` (holding the
  owner's pid), so that two sweeps never write into the same folder; the kernel releases it
  when the owner ends, even by ``SIGKILL``.
* local worker processes that exit when the sweep process dies (``PR_SET_PDEATHSIG`` on
  Linux, and on every platform a thread that polls the parent's pid), so that killing a
  sweep leaves no orphaned workers computing for nobody.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import re
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._portable import portable
from ..errors import InvalidInputError, InvalidTypeError, SweepLockedError
from ..limits import allow_large, large_allowed
from ..validation import as_int
from .config import Configuration
from .rollouts import run_rollouts

__all__ = ["LOCK_NAME", "Task", "check_scheduler", "execute", "output_lock", "progress_bar"]

LOCK_NAME = ".delayshield.lock"
"""The lock file inside a sweep's or study's output folder."""

Task = tuple[Configuration, list[int]]
"""A unit of work (a configuration and the ids, row indices of ``x0s``, of its rollouts)."""

_PARENT_POLL = 0.5  # seconds between two checks of the parent's pid in a worker
_PR_SET_PDEATHSIG = 1


@contextlib.contextmanager
def output_lock(folder: str | Path) -> Iterator[None]:
    """Hold an exclusive lock on ``folder`` for the length of the ``with`` block.

    The lock is an ``fcntl.flock`` on ``folder/.delayshield.lock``, which holds the pid of
    the owner. It is released when the block ends or the process ends, however it ends
    (the kernel drops ``flock`` locks of a killed process). On platforms without ``fcntl``
    no lock is taken.

    Raises
    ------
    SweepLockedError
        If another process (or another open of the lock in this process) holds the lock;
        the message names the holder's pid.

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as folder, output_lock(folder):
    ...     pass
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    path = Path(folder) / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise SweepLockedError(
                f"{folder} is locked by another sweep (pid {holder}, lock file {path}); wait "
                "for it to finish or choose another output folder"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # closing the last descriptor releases the flock


# ------------------------------------------------------------------ worker parent-death
def _set_parent_death_signal() -> None:
    """Linux: ask the kernel to SIGKILL this process when its parent dies."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - no prctl: the thread remains
        pass


def _watch_parent(parent: int, sweep_pid: int) -> None:
    while True:
        time.sleep(_PARENT_POLL)
        if os.getppid() != parent or not _pid_alive(sweep_pid):
            os._exit(1)


def _worker_init(sweep_pid: int, direct_child: bool) -> None:
    """Initializer of local worker processes: exit when the sweep process dies.

    ``direct_child`` is true when the sweep process starts the workers itself (the
    ``fork`` and ``spawn`` start methods); with ``forkserver`` their parent is the fork
    server, which ends with the sweep process.
    """
    _set_parent_death_signal()
    parent = os.getppid()
    # the sweep may have died before the death signal was armed (the worker has already
    # been re-parented then)
    if (direct_child and parent != sweep_pid) or not _pid_alive(sweep_pid):
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent, sweep_pid), daemon=True,
                     name="delayshield-parent-watch").start()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - exists, owned by someone else
        return True
    return True


# ------------------------------------------------------------------ execution
def _run_task(config: Configuration, x0s: NDArray[np.float64], ids: list[int], seed: int,
              large: bool) -> list[dict[str, Any]]:
    """Run one task; re-enter :func:`~delayshield.limits.allow_large` in a worker when the
    sweep was started inside it (context variables do not cross processes)."""
    with allow_large() if large else contextlib.nullcontext():
        return run_rollouts(config, x0s, ids, seed)


def progress_bar(total: int, name: str) -> Any:
    """A tqdm progress bar of ``total`` rollouts on standard error."""
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit="rollout")


def execute(
    tasks: Sequence[Task],
    x0s: NDArray[np.float64],
    seed: int,
    workers: int | None,
    scheduler: str | None,
) -> Iterator[list[dict[str, Any]]]:
    """Run ``tasks`` and yield the rows of each as it finishes (in completion order).

    Parameters
    ----------
    tasks : sequence of (Configuration, list of int)
        Each configuration with the rollout ids (indices into ``x0s``) to run.
    x0s : (n, n_x) ndarray
        All initial states of the sweep.
    seed : int
        The sweep's seed (disturbances are seeded by ``(seed, rollout)``).
    workers : int or None
        Local processes (``None``: the CPU count; ``0``: this process).
    scheduler : str or None
        ``"local:N"`` or the address of a Dask scheduler (overrides ``workers``).
    """
    if not tasks:
        return
    large = large_allowed()
    if scheduler is not None:
        yield from _execute_dask(tasks, x0s, seed, scheduler, large)
        return
    n = (os.cpu_count() or 1) if workers is None else workers
    if n == 0 or len(tasks) == 1:
        for cfg, chunk in tasks:
            yield run_rollouts(cfg, x0s[chunk], chunk, seed)
        return
    context = multiprocessing.get_context()  # what ProcessPoolExecutor would take
    direct = context.get_start_method() != "forkserver"
    with ProcessPoolExecutor(max_workers=n, mp_context=context, initializer=_worker_init,
                             initargs=(os.getpid(), direct)) as pool:
        # user scenarios' factories, class-K lambdas: by value where pickle fails
        futures = [pool.submit(_run_task, portable(cfg), x0s[chunk], chunk, seed, large)
                   for cfg, chunk in tasks]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            for fut in futures:
                fut.cancel()


_ADDRESS = re.compile(r"^(?:[a-z][a-z0-9+.-]*://)?[A-Za-z0-9_.\-\[\]:]+:\d+$")


def check_scheduler(scheduler: Any) -> int | None:
    """Validate a ``scheduler=`` value before anything runs.

    Returns ``N`` for ``"local:N"`` (a local cluster of ``N`` workers), None for the address
    of a running Dask scheduler (``"tcp://10.0.0.5:8786"``, ``"10.0.0.5:8786"``) or None.

    Raises
    ------
    InvalidTypeError
        Not a string.
    InvalidInputError
        Neither ``local:N`` (``N`` a positive integer within the ``workers`` limit) nor an
        address ``[PROTOCOL://]HOST:PORT``.
    """
    if scheduler is None:
        return None
    if not isinstance(scheduler, str):
        raise InvalidTypeError(f"scheduler must be a string ('local:N' or a Dask scheduler "
                               f"address), got {scheduler!r} ({type(scheduler).__name__})")
    if scheduler.startswith("local:"):
        text = scheduler.split(":", 1)[1]
        try:
            n = int(text)
        except ValueError:
            raise InvalidInputError(
                f"scheduler 'local:N' needs an integer N >= 1, got {scheduler!r}") from None
        return as_int(n, "scheduler 'local:N': N", minimum=1, limit="workers")
    if not _ADDRESS.match(scheduler):
        raise InvalidInputError(
            "scheduler must be 'local:N' (a local cluster of N workers) or the address of a "
            f"running Dask scheduler, [PROTOCOL://]HOST:PORT (e.g. tcp://10.0.0.5:8786); got "
            f"{scheduler!r}")
    return None


def _execute_dask(
    tasks: Sequence[Task],
    x0s: NDArray[np.float64],
    seed: int,
    scheduler: str,
    large: bool,
) -> Iterator[list[dict[str, Any]]]:
    try:
        from dask.distributed import Client, LocalCluster
        from dask.distributed import as_completed as dask_completed
    except ImportError:
        raise InvalidInputError(
            "scheduler= needs Dask distributed: pip install -e '.[dist]' (from the repository)"
        ) from None
    cluster = None
    n = check_scheduler(scheduler)
    if n is not None:
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures = [client.submit(_run_task, cfg, x0s[chunk], chunk, seed, large, pure=False)
                   for cfg, chunk in tasks]
        for fut in dask_completed(futures):
            yield fut.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
