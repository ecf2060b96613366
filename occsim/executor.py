"""Running a stage's tasks: in this process, or on a pool of local worker processes.

Every stage (convert, occlude, synth) splits its work into independent tasks
whose results do not depend on where or in which order they run. Tasks report
progress through :func:`report`; the bar in the parent process counts it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

from tqdm import tqdm

_report: Callable[[int], None] | None = None


def report(n: int) -> None:
    """Count ``n`` units of work done (scenarios, samples) towards the progress bar."""
    if _report is not None:
        _report(n)


def _init_worker(q) -> None:
    global _report
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    _report = q.put


def default_workers() -> int:
    """All the cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def run_tasks(
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    workers: int,
    total: int,
    desc: str,
    unit: str,
    progress: bool = True,
) -> list[Any]:
    """Run ``fn`` on every task and return the results in task order.

    The first task to raise stops the run: the others are cancelled and the
    error propagates, so a stage never carries on past a failure it was told
    to stop at.
    """
    global _report
    bar = tqdm(total=total, desc=desc, unit=unit, disable=not progress, dynamic_ncols=True, smoothing=0.1)
    try:
        if workers <= 1 or len(tasks) <= 1:
            _report = bar.update
            try:
                return [fn(task) for task in tasks]
            finally:
                _report = None
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        results: list[Any] = [None] * len(tasks)
        with ProcessPoolExecutor(
            min(workers, len(tasks)), mp_context=ctx, initializer=_init_worker, initargs=(q,)
        ) as pool:
            pending = {pool.submit(fn, task): i for i, task in enumerate(tasks)}
            try:
                while pending:
                    done, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                    _drain(q, bar)
                    for future in done:
                        results[pending.pop(future)] = future.result()
            except BaseException:
                for future in pending:
                    future.cancel()
                pool.shutdown(wait=True, cancel_futures=True)
                raise
        _drain(q, bar)
        return results
    finally:
        bar.close()


def _drain(q, bar) -> None:
    while True:
        try:
            bar.update(q.get_nowait())
        except queue.Empty:
            return
