"""Benchmark of ``occsim convert`` against decode-only time, measured in the same run.

Decode-only is what any reader of WOMD pays: tf.data reads the records and the
official ``Scenario.FromString`` parses them. ``occsim convert`` runs with one
and with two workers on the same records (the corpus of ``corpus.py``). Each
measurement runs in a fresh process so that its peak RSS is its own, ``--runs``
times in turn with the others; the fastest run of each counts, and the spread
(slowest over fastest) shows how noisy the machine was, and so do the cores
found free before and after (:func:`corpus.free_cores`).

    python benchmarks/convert.py [--scenarios 1000] [--files 4] [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from corpus import REAL, WORK, decode_only, fastest_of, free_cores, in_child, make_corpus, peak_rss_mb


def child(mode: str, paths: list[str], out: str) -> dict:
    """One measurement, in this (fresh) process."""
    if mode == "decode":
        return decode_only(paths)
    from occsim.womd.convert import convert

    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    summary = convert(paths, out, shard_size=125, workers=int(mode[-1]), progress=False)
    return {"seconds": time.perf_counter() - start, "scenarios": summary.tally.scenarios, "peak_rss_mb": peak_rss_mb()}


MODES = ("decode", "convert1", "convert2")


def measure(mode: str, paths: list[Path], out: Path) -> dict:
    return in_child(__file__, mode, "--out", out, *paths)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", type=int, default=1000)
    parser.add_argument("--files", type=int, default=4)
    parser.add_argument("--runs", type=int, default=3, help="runs of each measurement; the fastest counts")
    parser.add_argument("--child")
    parser.add_argument("--out")
    parser.add_argument("paths", nargs="*")
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.paths, args.out)))
        return 0
    if not REAL.exists():
        print(f"skipped: the real WOMD scene is not at {REAL}")
        return 0
    paths = make_corpus(args.scenarios, args.files)
    bytes_in = sum(p.stat().st_size for p in paths)
    out = WORK / "convert-out"
    free_before = free_cores()
    runs = fastest_of(args.runs, {mode: lambda mode=mode: measure(mode, paths, out) for mode in MODES})
    free_after = free_cores()
    bytes_out = sum(p.stat().st_size for p in out.glob("*.parquet"))
    small = make_corpus(args.scenarios // 4, 1)
    small_rss = measure("convert1", small, WORK / "convert-out-small")["peak_rss_mb"]

    ms = {k: 1000 * r["seconds"] / r["scenarios"] for k, r in runs.items()}
    print(
        f"corpus: {runs['decode']['scenarios']} scenarios, {bytes_in / 1e6:.0f} MB in {len(paths)} files "
        "(the real scene, rotated copies)"
    )
    print(f"fastest of {args.runs} runs each")
    print(f"{'':24}{'ms/scenario':>12}{'MB/s':>8}{'peak RSS MB':>13}{'spread':>8}")
    for key, label in (
        ("decode", "decode-only (tf.data)"),
        ("convert1", "convert, 1 worker"),
        ("convert2", "convert, 2 workers"),
    ):
        r = runs[key]
        print(
            f"{label:24}{ms[key]:>12.2f}{bytes_in / 1e6 / r['seconds']:>8.0f}{r['peak_rss_mb']:>13.0f}"
            f"{r['spread']:>8.2f}"
        )
    print(f"convert/decode-only, 1 worker:   {ms['convert1'] / ms['decode']:.2f}   (target <= 3)")
    print(f"speed-up of 2 workers over 1:    {ms['convert1'] / ms['convert2']:.2f}   (target >= 1.8)")
    print(f"cores free, of 2:                {free_before:.2f} before, {free_after:.2f} after (quiet: 2)")
    print(f"output bytes / input bytes:      {bytes_out / bytes_in:.3f}  (target <= 0.5)")
    print(
        f"peak RSS, 1 worker, {args.scenarios // 4} vs {runs['decode']['scenarios']} scenarios: "
        f"{small_rss:.0f} vs {runs['convert1']['peak_rss_mb']:.0f} MB (target: flat; per process with 2 workers)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
