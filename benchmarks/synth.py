"""Benchmark of ``occsim synth``: scenarios per second with one worker and with two.

Both runs make the same scenarios into the same number of shards (one task per shard), so the
second can use two processes; the one-worker run is the baseline the other is a ratio of, and
the script checks that both wrote the same bytes. A run's time includes starting its worker
processes and building the road layouts there, as a user's run does.

    python benchmarks/synth.py [--scenarios 500] [--shards 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from occsim.synth import synthesize  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", type=int, default=500)
    parser.add_argument("--shards", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="occsim-synth-bench-") as tmp:
        runs = {}
        for workers in (1, 2):
            out = Path(tmp) / f"workers-{workers}"
            runs[workers] = synthesize(
                out, args.scenarios, shards=args.shards, seed=args.seed, workers=workers, progress=False
            )
        same = [p.read_bytes() for p in runs[1].files] == [p.read_bytes() for p in runs[2].files]

    base = runs[1]
    print(f"synth: {args.scenarios} scenarios in {args.shards} shards, seed {args.seed}")
    per = base.scenarios
    print(f"  {base.tracks / per:.1f} tracks and {base.bytes / per / 1e3:.0f} kB per scenario")
    for workers, run in runs.items():
        rate = run.scenarios / run.seconds
        print(
            f"  workers={workers}: {run.seconds:6.2f} s  {rate:7.1f} scenarios/s  "
            f"{run.bytes / run.seconds / 1e6:6.1f} MB/s  x{base.seconds / run.seconds:.2f} of workers=1"
        )
    print(f"  same bytes with 1 and 2 workers: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
