"""Scaling of ``occsim convert``: local processes, and Dask with 1 and 2 workers.

On the corpus of ``corpus.py``, each run in a fresh process, it prints
scenarios/s and the speed-up over one worker. The Dask runs use a LocalCluster
started before the clock, as a user's running cluster would be (``--scheduler``);
the local runs include starting their worker processes, as every local run does.

    python benchmarks/scale.py [--scenarios 400]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time

from corpus import REAL, WORK, in_child, make_corpus

RUNS = (("local", 1), ("local", 2), ("dask", 1), ("dask", 2))


def child(executor: str, workers: int, paths: list[str]) -> dict:
    from occsim.womd.convert import convert

    out = WORK / f"scale-{executor}-{workers}"
    shutil.rmtree(out, ignore_errors=True)
    cluster = None
    if executor == "dask":
        from distributed import LocalCluster

        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
        )
    start = time.perf_counter()
    summary = convert(
        paths,
        out,
        shard_size=50,
        workers=workers,
        executor=executor,
        scheduler=cluster.scheduler_address if cluster else None,
        progress=False,
    )
    seconds = time.perf_counter() - start
    if cluster is not None:
        cluster.close()
    return {"seconds": seconds, "scenarios": summary.tally.scenarios}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", type=int, default=400)
    parser.add_argument("--child", nargs="+")
    args = parser.parse_args()
    if args.child:
        executor, workers, *paths = args.child
        print(json.dumps(child(executor, int(workers), paths)))
        return 0
    if not REAL.exists():
        print(f"skipped: the real WOMD scene is not at {REAL}")
        return 0
    paths = [str(p) for p in make_corpus(args.scenarios, 4)]
    rates = {}
    for executor, workers in RUNS:
        result = in_child(__file__, executor, workers, *paths)
        rates[executor, workers] = result["scenarios"] / result["seconds"]
    print(f"convert, {args.scenarios} scenarios")
    print(f"{'executor':10}{'workers':>8}{'scenarios/s':>13}{'vs 1 worker':>13}")
    for executor, workers in RUNS:
        rate = rates[executor, workers]
        print(f"{executor:10}{workers:>8}{rate:>13.1f}{rate / rates[executor, 1]:>12.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
