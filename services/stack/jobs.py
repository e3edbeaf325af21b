"""Batch work spread over local worker processes or a Ray cluster, results in submission order.

``socnav evaluate`` and ``socnav collect`` hand :func:`run_jobs` a list of items and a module-level
*chunk function* ``function(chunk, done=None) -> list`` (one result per item of the chunk, in
order; ``done(result)`` after each when given). Items are cut into contiguous chunks, so a chunk
can build its planners once; results come back in item order whatever the backend, so a run with
any number of workers writes the same bytes as one in this process:

- ``jobs == 1``, no Ray: one chunk in this process, ``done`` after every item (the progress bar
  moves per episode);
- ``jobs > 1``: a pool of ``jobs`` worker processes (each with one torch thread, so workers do not
  fight over the cores); progress per chunk;
- ``ray=ADDRESS``: one Ray task per chunk on the cluster at ``ADDRESS`` (``host:port`` of a head
  started with ``ray start --head``, ``ray://host:port`` for Ray Client, or ``auto``); every node
  needs socnav installed (``pip install -e '.[ray]'``). Ray is imported only here and only then.
"""

from __future__ import annotations

import functools
import math
import os
import re
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from shared.errors import ConfigError

ChunkFunction = Callable[..., list]
_ADDRESS = re.compile(r"^(auto|(ray://)?[A-Za-z0-9.\-]+:\d{1,5})$")


def check_jobs(jobs: Any) -> int:
    """``jobs`` if it is a whole number >= 1; else a ConfigError naming ``--jobs``."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"--jobs: the number of worker processes must be a whole number >= 1, got {jobs!r}")
    return jobs


def check_ray_address(address: Any) -> str:
    """``address`` if it looks like a Ray address (``host:port``, ``ray://host:port``, ``auto``);
    else a ConfigError naming ``--ray``."""
    if not isinstance(address, str) or not _ADDRESS.match(address) or (
            address != "auto" and not 0 < int(address.rsplit(":", 1)[1]) < 65536):
        raise ConfigError(f"--ray: expected a Ray cluster address HOST:PORT, ray://HOST:PORT or auto, "
                          f"got {address!r}")
    return address


def chunks(items: Sequence, parts: int) -> list[list]:
    """``items`` cut into at most ``parts`` contiguous chunks of near-equal size, in order."""
    parts = max(1, min(parts, len(items)))
    size = math.ceil(len(items) / parts) if items else 0
    return [list(items[start:start + size]) for start in range(0, len(items), size)] if size else []


def run_jobs(function: ChunkFunction, items: Sequence, jobs: int = 1, ray: str | None = None,
             done: Callable[[Any], object] | None = None, chunks_per_worker: int = 4,
             warm: Callable[[], object] | None = None) -> list:
    """``function`` over every item (in chunks), the results flat and in item order.

    ``done(result)`` is called for every result as it arrives (per item in this process, per chunk
    elsewhere). With ``jobs > 1`` the items go out in ``jobs * chunks_per_worker`` chunks; with
    ``ray`` in as many chunks per cluster CPU. ``warm()`` runs here before local workers fork, so
    they inherit what it imports (numba kernels, torch) instead of each importing it again.
    """
    if ray is not None:
        return _run_ray(function, items, check_ray_address(ray), done, chunks_per_worker)
    jobs = check_jobs(jobs)
    if jobs == 1 or len(items) <= 1:
        return list(function(list(items), done=done))
    parts = chunks(items, jobs * chunks_per_worker)
    if warm is not None:
        warm()
    results: list[list | None] = [None] * len(parts)
    with ProcessPoolExecutor(max_workers=min(jobs, len(parts)), initializer=_one_torch_thread) as pool:
        futures = {pool.submit(function, part): index for index, part in enumerate(parts)}
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            for result in results[futures[future]] or ():
                if done is not None:
                    done(result)
    return [result for part in results for result in part or ()]


def _one_torch_thread() -> None:
    """Worker start: one intra-op thread for torch (and OpenMP), set before torch is imported."""
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    import sys
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _ray_chunk(function: ChunkFunction, chunk: list) -> list:
    """A chunk on a Ray worker, with one torch thread as in a local worker process."""
    _one_torch_thread()
    return function(chunk)


def _run_ray(function: ChunkFunction, items: Sequence, address: str,
             done: Callable[[Any], object] | None, chunks_per_worker: int) -> list:
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("--ray: Ray is not installed; install the optional extra: pip install -e '.[ray]'") \
            from exc
    import logging

    _reachable(address)
    try:
        ray.init(address=address, logging_level=logging.ERROR, log_to_driver=False,
                 configure_logging=True)
    except Exception as exc:  # Ray raises ConnectionError, RuntimeError or ValueError by version
        raise ConfigError(f"--ray: cannot connect to a Ray cluster at {address!r}: {exc}") from exc
    try:
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        parts = chunks(items, cpus * chunks_per_worker)
        remote = ray.remote(num_cpus=1)(_ray_chunk)
        pending = {remote.remote(function, part): index for index, part in enumerate(parts)}
        results: list[list | None] = [None] * len(parts)
        waiting = list(pending)
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=1)
            for ref in ready:
                results[pending[ref]] = ray.get(ref)
                for result in results[pending[ref]] or ():
                    if done is not None:
                        done(result)
        return [result for part in results for result in part or ()]
    finally:
        ray.shutdown()


def _reachable(address: str, timeout: float = 5.0) -> None:
    """A ConfigError naming ``--ray`` unless a TCP connection to ``address``'s host and port opens
    within ``timeout`` s (``ray.init`` itself retries a dead address for minutes)."""
    import socket

    if address == "auto":
        return
    host, port = address.removeprefix("ray://").rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise ConfigError(f"--ray: no Ray cluster answers at {address!r} ({exc}); start one with "
                          "`ray start --head` and give its address") from exc


def each(function: Callable[[Any], Any]) -> ChunkFunction:
    """A chunk function applying a module-level one-item ``function`` to every item of a chunk."""
    return functools.partial(_each, function)


def _each(function: Callable[[Any], Any], chunk: list, done: Callable[[Any], object] | None = None) -> list:
    results = []
    for item in chunk:
        results.append(function(item))
        if done is not None:
            done(results[-1])
    return results
