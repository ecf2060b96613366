"""Benchmark of ``occsim convert`` against decode-only time, measured in the same run.

Decode-only is what any reader of WOMD pays: tf.data reads the records and the
official ``Scenario.FromString`` parses them. ``occsim convert`` runs with one
and with two workers on the same records (the corpus of ``corpus.py``). With
``--source s3`` it converts, with one worker, the same files from disk and from a
bucket on a local S3 server (moto, on 127.0.0.1, in this process), and prints
the two rates side by side, the plain transfer's beside them, and the peak memory
of converting from the bucket half the files against all of them. Each
measurement runs in a fresh process so that its peak RSS is its own, ``--runs``
times in turn with the others; the fastest run of each counts, and the spread
(slowest over fastest) shows how noisy the machine was, and so do the cores
found free before and after (:func:`corpus.free_cores`).

Every run of convert pays a fixed start, printed on its own (the run of a one-scenario
corpus): numba loads its registries and the cached decoder, and the inputs are scanned. The
speed-up of two workers is bounded by that serial part, so the default corpus is 4000
scenarios (about 8 of WOMD's files), where the start weighs little, as it does in a real run
over hundreds of files; ``--scenarios 1000`` shows how much it weighs in a short one.

    python benchmarks/convert.py [--scenarios 4000] [--files 4] [--runs 3] [--source disk|s3]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shutil
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from corpus import REAL, WORK, decode_only, fastest_of, free_cores, in_child, make_corpus, peak_rss_mb


def child(mode: str, paths: list[str], out: str) -> dict:
    """One measurement, in this (fresh) process."""
    if mode == "decode":
        return decode_only(paths)
    if mode == "fetch":
        return fetch_only(paths)
    from occsim.womd.convert import convert

    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    summary = convert(paths, out, shard_size=125, workers=int(mode[-1]), progress=False)
    return {"seconds": time.perf_counter() - start, "scenarios": summary.tally.scenarios, "peak_rss_mb": peak_rss_mb()}


MODES = ("decode", "convert1", "convert2")


def fetch_only(urls: list[str]) -> dict:
    """The plain transfer of the files, streamed through once, as convert's reader streams them."""
    from occsim import storage

    start = time.perf_counter()
    for url in urls:
        with storage.open_stream(url) as f:
            while f.read(1 << 20):
                pass
    return {"seconds": time.perf_counter() - start, "scenarios": 0, "peak_rss_mb": peak_rss_mb()}


def measure(mode: str, paths: list[Path], out: Path) -> dict:
    return in_child(__file__, mode, "--out", out, *paths)


@contextlib.contextmanager
def local_s3(paths: list[Path]) -> Iterator[list[str]]:
    """The files in a bucket on a moto S3 server on loopback, named as WOMD names its shards; their URLs.

    The server's address and its test credentials are put in the environment, where s3fs (in the
    children that convert) finds them, as it would a real endpoint's.
    """
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # a line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    os.environ.update(
        AWS_ENDPOINT_URL=f"http://{host}:{port}",
        AWS_ACCESS_KEY_ID="bench",
        AWS_SECRET_ACCESS_KEY="bench",
        AWS_DEFAULT_REGION="us-east-1",
    )
    import s3fs

    fs = s3fs.S3FileSystem()
    fs.mkdir("occsim-bench")
    urls = []
    for i, path in enumerate(paths):
        key = f"occsim-bench/uncompressed/scenario/training/training.tfrecord-{i:05d}-of-{len(paths):05d}"
        fs.put_file(str(path), key)
        urls.append(f"s3://{key}")
    try:
        yield urls
    finally:
        server.stop()


def compare_sources(args, paths: list[Path], out: Path) -> None:
    """Convert's rate from disk and from a bucket on a local S3 server, one worker each, same files; and its
    peak memory from the bucket, on these files and on a quarter of them."""
    bytes_in = sum(p.stat().st_size for p in paths)
    with local_s3(paths) as urls:
        runs = fastest_of(
            args.runs,
            {
                "disk": lambda: measure("convert1", paths, out),
                "s3": lambda: measure("convert1", urls, out),
                "fetch": lambda: measure("fetch", urls, out),
            },
        )
        half = measure("convert1", urls[: len(urls) // 2], out)
    print(f"corpus: {runs['disk']['scenarios']} scenarios, {bytes_in / 1e6:.0f} MB in {len(paths)} files")
    print(f"fastest of {args.runs} runs each, 1 worker, output on disk")
    print(f"{'':34}{'scenarios/s':>12}{'MB/s':>8}{'peak RSS MB':>13}{'spread':>8}")
    for key, label in (("disk", "convert from disk"), ("s3", "convert from s3:// (moto, loopback)")):
        r = runs[key]
        print(
            f"{label:34}{r['scenarios'] / r['seconds']:>12.1f}{bytes_in / 1e6 / r['seconds']:>8.0f}"
            f"{r['peak_rss_mb']:>13.0f}{r['spread']:>8.2f}"
        )
    print(f"bucket time / disk time:          {runs['s3']['seconds'] / runs['disk']['seconds']:.2f}")
    fetch = runs["fetch"]["seconds"]
    print(
        f"the bytes alone, streamed once from the bucket: {bytes_in / 1e6 / fetch:.0f} MB/s; convert from the bucket "
        f"takes {runs['s3']['seconds'] / fetch:.2f}x that (target: little more)"
    )
    print(
        f"peak RSS from the bucket, {len(urls) // 2} vs {len(urls)} files ({half['scenarios']} vs "
        f"{runs['s3']['scenarios']} scenarios): {half['peak_rss_mb']:.0f} vs {runs['s3']['peak_rss_mb']:.0f} MB "
        "(target: flat)"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", type=int, default=4000)
    parser.add_argument("--files", type=int, default=4)
    parser.add_argument("--runs", type=int, default=3, help="runs of each measurement; the fastest counts")
    parser.add_argument(
        "--source", choices=("disk", "s3"), default="disk", help="s3: convert from a local S3 bucket beside disk"
    )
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
    if args.source == "s3":
        compare_sources(args, paths, out)
        return 0
    free_before = free_cores()
    runs = fastest_of(args.runs, {mode: lambda mode=mode: measure(mode, paths, out) for mode in MODES})
    free_after = free_cores()
    bytes_out = sum(p.stat().st_size for p in out.glob("*.parquet"))
    small = make_corpus(args.scenarios // 4, 1)
    small_rss = measure("convert1", small, WORK / "convert-out-small")["peak_rss_mb"]
    start = fastest_of(args.runs, {"one": lambda: measure("convert1", make_corpus(1, 1), WORK / "convert-out-one")})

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
    print(
        f"fixed start, 1 worker:           {start['one']['seconds']:.2f} s (converting one scenario), "
        f"{start['one']['seconds'] / runs['convert1']['seconds']:.0%} of the 1-worker run"
    )
    print(f"cores free, of 2:                {free_before:.2f} before, {free_after:.2f} after (quiet: 2)")
    print(f"output bytes / input bytes:      {bytes_out / bytes_in:.3f}  (target <= 0.5)")
    print(
        f"peak RSS, 1 worker, {args.scenarios // 4} vs {runs['decode']['scenarios']} scenarios: "
        f"{small_rss:.0f} vs {runs['convert1']['peak_rss_mb']:.0f} MB (target: flat; per process with 2 workers)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
