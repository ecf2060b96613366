"""How long ``occsim render`` takes per panel, on one core.

Draws the real scene in ../shared/womd/ (or, without it, a generated one) as a
scene preview, a sample preview at limited observability, and the four-way
observability panel, each written to PNG, and prints milliseconds per panel.

    python benchmarks/render.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "womd" / "motion_data_one_scenario.tfrecord"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    if not REAL.exists():
        print(f"skipped: the real WOMD scene is not at {REAL}")
        return 0
    from occsim.occlusion.config import OccludeConfig
    from occsim.occlusion.samples import make_sample
    from occsim.render import draw_sample, draw_scene, observability_panels, render
    from occsim.womd.scenario import decode_scenario
    from occsim.womd.tfrecord import read_records

    scene = decode_scenario(next(read_records(REAL))[1])
    sample = make_sample(scene, scene.sdc_index, 10, OccludeConfig(prob=1.0))
    jobs = {
        "scene preview": (lambda: [(draw_scene, scene, "scene")], 1),
        "sample preview": (lambda: [(draw_sample, sample, "sample")], 1),
        "observability panel (4 panels)": (lambda: observability_panels(scene), 4),
    }
    with tempfile.TemporaryDirectory() as tmp:
        render(jobs["scene preview"][0](), Path(tmp) / "warm.png")
        print(f"{'':34}{'ms per panel':>14}")
        for name, (panels, count) in jobs.items():
            start = time.perf_counter()
            for i in range(args.repeat):
                render(panels(), Path(tmp) / f"{i}.png")
            ms = 1000 * (time.perf_counter() - start) / args.repeat / count
            print(f"{name:34}{ms:>14.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
