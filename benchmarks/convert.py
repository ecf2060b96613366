"""Benchmark of ``occsim convert`` against decode-only time, measured in the same run.

Decode-only is what any reader of WOMD pays: tf.data reads the records and the
official ``Scenario.FromString`` parses them. ``occsim convert`` runs with one
and with two workers on the same records. Each measurement runs in a fresh
process so that its peak RSS is its own.

The corpus is the real scene in ../shared/womd/, copied N times, each copy
rotated and moved by its own rigid transform and given its own id, so that no
two scenarios are byte-identical (sizes and types repeat; positions do not).

    python benchmarks/convert.py [--scenarios 1000]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "womd" / "motion_data_one_scenario.tfrecord"
WORK = Path(os.environ.get("OCCSIM_BENCH_DIR", "/tmp/occsim-bench-convert"))


def make_corpus(n: int, files: int) -> list[Path]:
    """N rotated copies of the real scene, spread over ``files`` TFRecord files."""
    from occsim.womd.protos import scenario_pb2
    from occsim.womd.tfrecord import read_records, write_records

    folder = WORK / f"corpus-{n}-{files}"
    paths = [folder / f"part-{i:02d}.tfrecord" for i in range(files)]
    if all(p.exists() for p in paths):
        return paths
    folder.mkdir(parents=True, exist_ok=True)
    base = scenario_pb2().Scenario.FromString(next(read_records(REAL))[1])
    per_file = math.ceil(n / files)
    for f, path in enumerate(paths):
        records = []
        for i in range(f * per_file, min(n, (f + 1) * per_file)):
            s = scenario_pb2().Scenario()
            s.CopyFrom(base)
            angle = 2 * math.pi * ((i * 0.618034) % 1.0)
            c, si, dx, dy = math.cos(angle), math.sin(angle), 37.1 * i, -11.3 * i
            s.scenario_id = f"{i:016x}"
            for t in s.tracks:
                for st in t.states:
                    x, y = st.center_x, st.center_y
                    st.center_x, st.center_y = c * x - si * y + dx, si * x + c * y + dy
                    st.heading += angle
                    vx, vy = st.velocity_x, st.velocity_y
                    st.velocity_x, st.velocity_y = c * vx - si * vy, si * vx + c * vy
            for feat in s.map_features:
                kind = feat.WhichOneof("feature_data")
                msg = getattr(feat, kind)
                pts = getattr(msg, "polyline", None) or getattr(msg, "polygon", None) or []
                if kind == "stop_sign":
                    pts = [msg.position]
                for p in pts:
                    p.x, p.y = c * p.x - si * p.y + dx, si * p.x + c * p.y + dy
            records.append(s.SerializeToString())
        write_records(path, records)
        print(f"  made {path} ({len(records)} scenarios)", file=sys.stderr)
    return paths


def child(mode: str, paths: list[str], out: str) -> dict:
    """One measurement, in this (fresh) process."""
    start = time.perf_counter()
    if mode == "decode":
        os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
        import tensorflow as tf

        from occsim.womd.protos import scenario_pb2

        parse = scenario_pb2().Scenario.FromString
        start = time.perf_counter()
        count = 0
        for record in tf.data.TFRecordDataset(paths).as_numpy_iterator():
            parse(record)
            count += 1
    else:
        from occsim.convert import convert

        shutil.rmtree(out, ignore_errors=True)
        summary = convert(paths, out, shard_size=125, workers=int(mode[-1]), progress=False)
        count = summary.tally.scenarios
    seconds = time.perf_counter() - start
    peak = max(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    )
    return {"mode": mode, "seconds": seconds, "scenarios": count, "peak_rss_mb": peak / 1024}


def measure(mode: str, paths: list[Path], out: Path) -> dict:
    run = subprocess.run(
        [sys.executable, __file__, "--child", mode, "--out", str(out), *map(str, paths)],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(run.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", type=int, default=1000)
    parser.add_argument("--files", type=int, default=4)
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
    out = WORK / "out"
    decode = measure("decode", paths, out)
    results = {m: measure(m, paths, out) for m in ("convert1", "convert2")}
    bytes_out = sum(p.stat().st_size for p in out.glob("*.parquet"))
    small = make_corpus(args.scenarios // 4, 1)
    small_rss = measure("convert1", small, WORK / "out-small")["peak_rss_mb"]

    n = decode["scenarios"]
    ms = {k: 1000 * v["seconds"] / v["scenarios"] for k, v in {"decode": decode, **results}.items()}
    print(f"corpus: {n} scenarios, {bytes_in / 1e6:.0f} MB in {len(paths)} files (the real scene, rotated copies)")
    print(f"{'':24}{'ms/scenario':>12}{'MB/s':>8}{'peak RSS MB':>13}")
    for key, label in (
        ("decode", "decode-only (tf.data)"),
        ("convert1", "convert, 1 worker"),
        ("convert2", "convert, 2 workers"),
    ):
        r = {"decode": decode, **results}[key]
        print(f"{label:24}{ms[key]:>12.2f}{bytes_in / 1e6 / r['seconds']:>8.0f}{r['peak_rss_mb']:>13.0f}")
    print(f"convert/decode-only, 1 worker:   {ms['convert1'] / ms['decode']:.2f}   (target <= 4)")
    print(f"speed-up of 2 workers over 1:    {ms['convert1'] / ms['convert2']:.2f}   (target >= 1.7)")
    print(f"output bytes / input bytes:      {bytes_out / bytes_in:.3f}  (target <= 0.5)")
    print(
        f"peak RSS, 1 worker, {args.scenarios // 4} vs {n} scenarios: {small_rss:.0f} vs "
        f"{results['convert1']['peak_rss_mb']:.0f} MB (target: flat)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
