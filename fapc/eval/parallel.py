"""``fapc evaluate --jobs N``: the scans scored in N worker processes.

Each worker loads every row's weights once (:class:`fapc.eval.evaluate.WeightFiles`), then
takes whole scans: it renders or reads the scan itself from its
:class:`~fapc.eval.scans.ScanSpec`, runs every variant on it and sends the
:class:`~fapc.eval.evaluate.ScanResult` objects back. Every scan is scored on its own from the
same seeds, so the figures are the serial run's; the per-frame timings are not, since the
workers share the machine's cores. Workers are spawned, not forked: a fork of a process
whose torch thread pool is running can deadlock.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import Any

from fapc._malloc import keep_freed_memory
from fapc.eval.evaluate import EvalConfig, ScanResult, Variant, WeightFiles, score_scan
from fapc.eval.scans import ScanSpec

log = logging.getLogger(__name__)

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

_worker: dict[str, Any] = {}  # one worker process's models and settings


def _start(files: WeightFiles, variants: Sequence[Variant], config: EvalConfig) -> None:
    keep_freed_memory()  # as the parent does (fapc.cli); a spawned worker starts afresh
    _worker.update(models=files.models(variants), variants=variants, config=config, warm=True)


def _score(spec: ScanSpec) -> tuple[str, dict[str, ScanResult]]:
    scan = spec.load()
    out = score_scan(scan, _worker["variants"], _worker["config"], _worker["models"],
                     warm=_worker["warm"])
    _worker["warm"] = False
    return scan.name, out


def evaluate_parallel(specs: Sequence[ScanSpec], variants: Sequence[Variant],
                      config: EvalConfig, files: WeightFiles,
                      jobs: int) -> dict[str, list[ScanResult]]:
    """:func:`fapc.eval.evaluate.evaluate` over ``specs`` in ``jobs`` processes; the results
    are in the order of ``specs``, as the serial run gives them."""
    results: dict[str, list[ScanResult]] = {v.name: [] for v in variants}
    if not specs:
        return results
    context = multiprocessing.get_context("spawn")
    with _thread_pools(files.threads), ProcessPoolExecutor(
            max_workers=min(jobs, len(specs)), mp_context=context, initializer=_start,
            initargs=(files, variants, config)) as pool:
        for done, (name, out) in enumerate(pool.map(_score, specs), start=1):
            for variant in variants:
                results[variant.name].append(out[variant.name])
            log.info("%s: %d variants scored (%d of %d scans)", name, len(variants), done,
                     len(specs))
    return results


@contextmanager
def _thread_pools(threads: int) -> Iterator[None]:
    """The workers' BLAS and OpenMP pools at ``threads`` (when > 0 and the caller's
    environment does not set them): they size themselves from the environment when
    numpy and torch load, which in a spawned worker is before any code of ours runs. Left
    at a pool per core, each worker's numpy kept a second core busy for a 5% gain, and two
    workers on 2 cores ran no faster than one."""
    names = [n for n in THREAD_VARIABLES if n not in os.environ] if threads > 0 else []
    os.environ.update({n: str(threads) for n in names})
    try:
        yield
    finally:
        for name in names:
            os.environ.pop(name, None)
