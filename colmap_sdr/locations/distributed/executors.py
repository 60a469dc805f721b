"""Running the patch SDRs (2.6): one retry loop over any ``concurrent.futures.Executor``.

``executor="process"`` runs the patches in a local process pool, ``"dask"`` on a Dask cluster
through ``Client.get_executor`` and ``"serial"`` one after the other in this process; the
same loop resubmits a failed patch up to ``max_retries`` times on all three and rebuilds a
process pool that a lost worker broke. tqdm, threadpoolctl and dask are imported only here,
when patches are solved, so importing the package stays light and dask stays optional.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures as cf
import contextlib
import functools
import logging
import multiprocessing
import os
from collections.abc import Iterator
from typing import Any, Callable

import numpy as np

from ...core.graph import induced_edge_mask
from ..estimate import estimate_locations
from ..problem import LocationOptions, LocationResult
from .options import DistributedOptions

logger = logging.getLogger(__name__)

PatchSolver = Callable[[np.ndarray, np.ndarray, int, LocationOptions], LocationResult]


class SerialExecutor(cf.Executor):
    """An executor that runs every call in this process when it is submitted."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as exc:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(exc)
        return future


def run_with_retries(
    new_executor: Callable[[], cf.Executor],
    fn: Callable[..., Any],
    tasks: list[tuple],
    *,
    max_retries: int,
    progress: Callable[[int], Any] | None = None,
    max_in_flight: int | None = None,
) -> list[Any]:
    """``fn(*task)`` for every task on an executor, resubmitting the calls that raise.

    Parameters
    ----------
    new_executor : callable
        Returns the executor; called once, and again whenever submitting raises
        ``BrokenExecutor`` (a process pool whose worker died). Every executor it returns is
        shut down here.
    fn : callable
        Picklable for executors of other processes.
    tasks : list of tuple
        Positional arguments of each call.
    max_retries : int
        Resubmissions of a call that raised (or whose worker was lost).
    progress : callable, optional
        Called with 1 whenever a task is finished: solved, or failed on its last try.
    max_in_flight : int, optional
        Most tasks submitted at once; 1 lets a :class:`SerialExecutor` report progress task by
        task. None submits everything.

    Returns
    -------
    list
        The result of every task in task order; None for a task that raised on all
        ``1 + max_retries`` tries.
    """
    results: list[Any] = [None] * len(tasks)
    if not tasks:
        return results
    tries = [0] * len(tasks)
    queue = collections.deque(range(len(tasks)))
    running: dict[cf.Future, int] = {}
    executor = new_executor()
    try:
        while queue or running:
            while queue and (max_in_flight is None or len(running) < max_in_flight):
                i = queue.popleft()
                try:
                    future = executor.submit(fn, *tasks[i])
                except cf.BrokenExecutor:
                    # Its pending calls fail with the same error and come back through the queue.
                    executor.shutdown(wait=True)
                    executor = new_executor()
                    future = executor.submit(fn, *tasks[i])
                running[future] = i
            done, _ = cf.wait(list(running), return_when=cf.FIRST_COMPLETED)
            for future in done:
                i = running.pop(future)
                try:
                    results[i] = future.result()
                except Exception as exc:  # noqa: BLE001 - includes a lost worker; retried, not fatal
                    tries[i] += 1
                    _log_failure(i, tries[i], max_retries, exc)
                    if tries[i] <= max_retries:
                        queue.appendleft(i)
                        continue
                if progress is not None:
                    progress(1)
    finally:
        executor.shutdown(wait=True)
    return results


def _log_failure(patch: int, attempt: int, max_retries: int, exc: BaseException) -> None:
    if attempt <= max_retries:
        logger.warning("patch %d: SDR failed (%s: %s); retry %d of %d", patch, type(exc).__name__, exc, attempt, max_retries)
    else:
        logger.warning("patch %d: SDR failed %d times (%s: %s); patch dropped", patch, attempt, type(exc).__name__, exc)


def _solve_patch(
    solver: PatchSolver | None,
    edges: np.ndarray,
    directions: np.ndarray,
    num_nodes: int,
    options: LocationOptions,
    threads: int | None,
) -> LocationResult:
    """One patch SDR; module level so that process pools and Dask can pickle it."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=threads):
        return (solver or estimate_locations)(edges, directions, num_nodes, options)


def _dask_client_class() -> type:
    try:
        from dask.distributed import Client
    except ImportError:
        raise ImportError(
            "executor='dask' needs dask.distributed, which is not installed: "
            'pip install "colmap-sdr[dask]"'
        ) from None
    return Client


def check_executor(options: DistributedOptions, client: Any | None) -> None:
    """Raise when ``options.executor`` cannot run with what was given.

    With ``executor='dask'`` and no client, the scheduler at ``options.scheduler_address`` is
    asked who it is (:func:`check_scheduler`): a run that would only reach it after hours of
    extraction and matching hears at once that it is not there.

    Raises
    ------
    TypeError
        ``client`` is neither None nor a Dask client (nothing with ``get_executor``).
    ValueError
        ``executor='dask'`` with neither a client nor a scheduler address, or with an address
        where no Dask scheduler answers.
    ImportError
        ``executor='dask'`` without a client and dask is not installed.
    """
    if client is not None and not callable(getattr(client, "get_executor", None)):
        raise TypeError(f"client={client!r} but expected a dask.distributed.Client or None (an "
                        "address goes to options.distributed.scheduler_address)")
    if options.executor != "dask":
        if client is not None:
            logger.warning("a Dask client was given but executor=%r: the client is not used", options.executor)
        return
    if client is None:
        if not options.scheduler_address:
            raise ValueError("executor='dask' needs options.scheduler_address or a client argument")
        _dask_client_class()
        check_scheduler(options.scheduler_address)


# Long enough for a scheduler across a network, short beside the 30 s of Dask's own default,
# which a user would otherwise wait for after the extraction and matching.
SCHEDULER_TIMEOUT_S = 5.0


async def _identity(address: str, timeout: float) -> Any:
    """What the server at ``address`` says it is (the "identity" call every Dask server
    answers), within ``timeout`` seconds."""
    from distributed.comm import connect

    async def ask() -> Any:
        comm = await connect(address, timeout=timeout)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    return await asyncio.wait_for(ask(), timeout)


def check_scheduler(address: str, timeout: float | None = None) -> None:
    """Raise unless a Dask scheduler answers at ``address`` within ``timeout`` seconds.

    Parameters
    ----------
    address : str
        E.g. ``"tcp://host:8786"``.
    timeout : float, optional
        Default :data:`SCHEDULER_TIMEOUT_S`.

    Raises
    ------
    ValueError
        ``address`` is no Dask address, nothing answers there in time, or what answers is not
        a Dask scheduler.
    """
    timeout = SCHEDULER_TIMEOUT_S if timeout is None else timeout
    where = f"no Dask scheduler at {address!r} (--scheduler, distributed.scheduler_address)"
    # asyncio.run needs a thread without a running event loop, which a notebook's is not.
    with cf.ThreadPoolExecutor(1, thread_name_prefix="colmap_sdr_scheduler") as pool:
        try:
            identity = pool.submit(asyncio.run, _identity(address, timeout)).result()
        except ValueError as exc:  # raised by Dask's address parser, before any connection
            raise ValueError(f"{where}: {exc}; an address looks like tcp://host:8786") from None
        except (OSError, asyncio.TimeoutError) as exc:
            raise ValueError(f"{where}: no answer within {timeout:g} s ({exc or 'timed out'})"
                             ) from None
        except Exception as exc:  # noqa: BLE001 - any other server's bytes, read as Dask's
            raise ValueError(f"{where}: what answers there speaks another protocol "
                             f"({type(exc).__name__})") from None
    if not isinstance(identity, dict) or identity.get("type") != "Scheduler":
        kind = identity.get("type") if isinstance(identity, dict) else type(identity).__name__
        raise ValueError(f"{where}: what answers there is a {kind}, not a scheduler")
    if not identity.get("workers"):
        logger.warning("the Dask scheduler at %s has no workers yet: patch SDRs sent to it wait "
                       "until one joins", address)


def _pool_context() -> multiprocessing.context.BaseContext:
    """The process pool's start method, chosen rather than left to the Python version (3.14
    moves Linux's default from fork to forkserver).

    "fork" where the platform has it: a worker starts as a copy of this process, with the
    solver already imported, and no user script is imported again (spawn and forkserver run
    the main module once more in every worker, so an unguarded script that calls the mapper
    would start it again there). Forking is safe here because when the location stage runs
    this process has no threads but its BLAS pool, which OpenBLAS re-creates after a fork:
    pycolmap's calls join their threads before they return, and the refinement's pycolmap work
    runs in its own child process (:mod:`colmap_sdr.colmap.child`). Elsewhere "spawn".
    """
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if "fork" in methods else "spawn")


@contextlib.contextmanager
def _executors(
    options: DistributedOptions, client: Any | None, num_tasks: int
) -> Iterator[tuple[Callable[[], cf.Executor], int | None]]:
    """The executor factory of ``options.executor`` and its in-flight bound."""
    kind = options.executor
    if kind == "process" and (options.num_workers == 1 or num_tasks == 1):
        kind = "serial"  # a pool of one only adds start-up and pickling
    if kind == "serial":
        yield SerialExecutor, 1
    elif kind == "process":
        workers = min(options.num_workers or os.cpu_count() or 1, num_tasks)
        yield functools.partial(cf.ProcessPoolExecutor, max_workers=workers,
                                mp_context=_pool_context()), None
    else:
        own = client is None
        if own:
            client = _dask_client_class()(options.scheduler_address)
        try:
            # pure=False: a retried patch must run again, not reuse the failed key.
            yield functools.partial(client.get_executor, pure=False), None
        finally:
            if own:
                client.close()


def solve_patches(
    edges: np.ndarray,
    directions: np.ndarray,
    patches: list[np.ndarray],
    options: DistributedOptions,
    *,
    client: Any | None = None,
    patch_solver: PatchSolver | None = None,
) -> list[LocationResult | None]:
    """The SDR (2.6) of every patch's induced subgraph, through the chosen executor.

    Parameters
    ----------
    edges : ndarray of int, shape (m, 2)
    directions : ndarray, shape (m, d)
    patches : list of ndarray
        Sorted node ids of every patch.
    options : DistributedOptions
        ``executor``, ``num_workers``, ``scheduler_address``, ``max_retries``,
        ``threads_per_patch``, ``show_progress`` and ``local`` (the patch SDR's options).
    client : dask.distributed.Client, optional
        Runs the patches when ``options.executor`` is "dask"; takes precedence over
        ``options.scheduler_address``.
    patch_solver : callable, optional
        Replaces :func:`~colmap_sdr.locations.estimate_locations` (same signature), e.g. to
        test failing workers; picklable for the process and Dask executors.

    Returns
    -------
    list of LocationResult or None
        One result per patch in patch order; None for a patch that failed on all
        ``1 + max_retries`` tries. The process pool, Dask and serial runs give the same
        results (the patch SDR is deterministic for fixed options).
    """
    from tqdm import tqdm

    check_executor(options, client)
    tasks = []
    for patch in patches:
        inside = induced_edge_mask(edges, patch)
        local = np.searchsorted(patch, edges[inside])
        tasks.append(
            (patch_solver, local, directions[inside], int(patch.size), options.local, options.threads_per_patch)
        )
    with _executors(options, client, len(tasks)) as (new_executor, max_in_flight), tqdm(
        total=len(tasks), desc="patch SDRs", unit="patch", disable=not options.show_progress
    ) as bar:
        return run_with_retries(
            new_executor, _solve_patch, tasks, max_retries=options.max_retries,
            progress=bar.update, max_in_flight=max_in_flight,
        )
