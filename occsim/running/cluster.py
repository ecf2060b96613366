"""Running a stage's tasks on Dask distributed: a cluster's scheduler, or a LocalCluster for the run.

Dask retries a task whose worker dies; since every task writes its shard under
a temporary name and renames it when complete, a retried task leaves the same
dataset as a run without faults.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from occsim.errors import OccsimError

SCHEDULER_TIMEOUT_S = 5
"""How long a run waits to reach the Dask scheduler at ``--scheduler`` before it gives up."""


def _client(executor):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise OccsimError("--executor dask needs Dask: pip install 'dask[distributed]'") from None
    if executor.scheduler:
        try:
            return Client(executor.scheduler, timeout=f"{SCHEDULER_TIMEOUT_S}s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise OccsimError(
                f"cannot reach the Dask scheduler at {executor.scheduler} within {SCHEDULER_TIMEOUT_S} s ({exc}); "
                "check the address and that `dask scheduler` runs there"
            ) from None
    cluster = LocalCluster(
        n_workers=executor.count, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
    )
    return Client(cluster), cluster


def run_on_dask(fn, tasks: Sequence[Any], sizes: Sequence[int | None], executor, bar) -> list[Any]:
    """Submit one Dask task per task, update ``bar`` as they finish, return the results in order."""
    from distributed import as_completed

    client, cluster = _client(executor)
    try:
        futures = client.map(fn, list(tasks), pure=False, retries=2)
        index = {f.key: i for i, f in enumerate(futures)}
        results: list[Any] = [None] * len(tasks)
        try:
            for future in as_completed(futures):
                i = index[future.key]
                results[i] = future.result()
                bar.update(sizes[i] or 0)
        except BaseException:
            client.cancel(futures)
            raise
        return results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
