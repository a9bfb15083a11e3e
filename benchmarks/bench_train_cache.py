"""Training input pipeline: images/s with the disk (memory-mapped) cache, the in-memory cache, and
decoding every JPEG per sample, side by side in one run.

    python benchmarks/bench_train_cache.py --data data/public/05-GKPr0-Data [--arch laksnet nvidia]
        [--repeats 3] [--threads 1] [--cache-dir DIR] [--out benchmarks/results/train_cache]

All three do the same work per sample except where the frame comes from: augmentation
(models.training.augment defaults), batching (batch 32) and to_input_tensor, as one training epoch's data
loading does (no model). One process; per repeat the three run one after the other (alternating,
so a load change hits all three); medians of --repeats epochs. Also timed: building each cache
(the first run: hash + decode + write for the disk cache) and opening the disk cache again (what
a second run pays: a stat and a hash-database lookup per file, the CRC check of every shard,
no JPEG read). The disk cache is measured with the operating system's page cache warm (it was
just written; 24 GiB of RAM here): from a cold disk the first epoch reads the shards once.
Writes <out>.json and <out>.md.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.training import cache as cache_mod  # noqa: E402
from models.training.augment import AugmentConfig  # noqa: E402
from models.training.cache import FrameCache  # noqa: E402
from models.training.dataset import SteeringDataset, make_samples  # noqa: E402
from models.core.preprocess import to_input_tensor  # noqa: E402
from models.recordings.drivelog import combine, read_recordings  # noqa: E402
from models.core.registry import get_preprocess  # noqa: E402

MODES = ("disk cache (memmap)", "in-memory cache", "decode per sample")


def epoch_images_per_s(ds: SteeringDataset, spec, batch_size: int, epoch: int) -> float:
    ds.set_epoch(epoch)
    loader = DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=0,
                        generator=torch.Generator().manual_seed(epoch))
    n = 0
    t0 = time.perf_counter()
    for images, _steer in loader:
        x = to_input_tensor(images, spec)
        n += x.shape[0]
    return n / (time.perf_counter() - t0)


def bench_arch(arch: str, samples, aug, args, cache_root: Path) -> dict:
    spec = get_preprocess(arch)
    t0 = time.perf_counter()
    mem = SteeringDataset(samples, spec, aug, cache=True)
    mem_build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    disk = SteeringDataset(samples, spec, aug, cache_dir=cache_root)
    disk_build_s = time.perf_counter() - t0
    reads = {"n": 0}
    real_read = cache_mod._read_bytes

    def counting_read(path):
        reads["n"] += 1
        return real_read(path)

    cache_mod._read_bytes = counting_read
    try:
        t0 = time.perf_counter()
        FrameCache(cache_root, spec).load([s.path for s in samples])     # what a second run does first
        reopen_s = time.perf_counter() - t0
    finally:
        cache_mod._read_bytes = real_read
    fresh = SteeringDataset(samples, spec, aug, cache=False)
    datasets = dict(zip(MODES, (disk, mem, fresh)))
    rates = {k: [] for k in MODES}
    for r in range(args.repeats):
        for k in MODES:
            rates[k].append(epoch_images_per_s(datasets[k], spec, args.batch_size, r))
    med = {k: statistics.median(v) for k, v in rates.items()}
    n = len(samples)
    return {
        "arch": arch, "input_hw": list(spec.input_hw), "images": n,
        "images_per_s": {k: {"median": round(med[k], 1), "all": [round(x, 1) for x in rates[k]]} for k in MODES},
        "ratio_disk_vs_memory": round(med[MODES[0]] / med[MODES[1]], 3),
        "ratio_disk_vs_decode": round(med[MODES[0]] / med[MODES[2]], 3),
        "build_s": {"in-memory cache (decode)": round(mem_build_s, 2),
                    "disk cache, first run (hash + decode + write)": round(disk_build_s, 2),
                    "disk cache, second run (open + verify)": round(reopen_s, 2)},
        "jpeg_reads_on_second_open": reads["n"],
        "cache_mib": round(mem.images.nbytes / 2**20, 1),
    }


def to_markdown(res: dict) -> str:
    lines = ["# Training input: disk cache vs in-memory cache vs decode per sample",
             "", f"{res['created_utc']}, {res['machine']}; data {', '.join(res['data'])} "
             f"({res['rows']} rows, center + side cameras), augmentation {res['augmentation']}, batch "
             f"{res['batch_size']}, {res['threads']} torch thread(s), medians of {res['repeats']} epochs; load average "
             f"at start {res['loadavg_start']}.", "",
             "| arch | input | images | disk cache (memmap) img/s | in-memory cache img/s | decode per sample img/s "
             "| disk / memory | disk / decode | first build: memory / disk s | second run open s (JPEG reads) | cache MiB |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for a in res["results"]:
        r, b = a["images_per_s"], a["build_s"]
        lines.append(
            f"| {a['arch']} | {a['input_hw'][1]}x{a['input_hw'][0]} | {a['images']:,} "
            f"| {r[MODES[0]]['median']:,.0f} | {r[MODES[1]]['median']:,.0f} | {r[MODES[2]]['median']:,.0f} "
            f"| {a['ratio_disk_vs_memory']:.2f}x | {a['ratio_disk_vs_decode']:.2f}x "
            f"| {b['in-memory cache (decode)']:.1f} / {b['disk cache, first run (hash + decode + write)']:.1f} "
            f"| {b['disk cache, second run (open + verify)']:.2f} ({a['jpeg_reads_on_second_open']}) | {a['cache_mib']:,.0f} |")
    lines += ["", f"Command: `{res['command']}`", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default = ROOT / "data" / "public" / "05-GKPr0-Data"
    p.add_argument("--data", nargs="+", default=[str(default if default.is_dir() else
                                                      ROOT / "tests" / "fixtures" / "lake_a_40")])
    p.add_argument("--arch", nargs="+", default=["laksnet", "nvidia"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--cache-dir", default=None, help="disk cache folder (default: a fresh temporary one, removed)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "train_cache"),
                   help="write <out>.json and <out>.md ('' : don't)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = combine(read_recordings(args.data))
    samples = make_samples(rows, steering_correction=0.2)
    aug = AugmentConfig.none() if args.no_augment else AugmentConfig()
    tmp = None
    cache_root = Path(args.cache_dir) if args.cache_dir else Path(tempfile.mkdtemp(prefix="bench-frame-cache-"))
    if not args.cache_dir:
        tmp = cache_root
    res = {"created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}, "
                      f"torch {torch.__version__}",
           "loadavg_start": " ".join(f"{x:.2f}" for x in os.getloadavg()),
           "data": [Path(d).name for d in args.data], "rows": len(rows), "augmentation": "off" if args.no_augment else "on",
           "batch_size": args.batch_size, "threads": args.threads, "repeats": args.repeats,
           "command": "python benchmarks/bench_train_cache.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "results": []}
    try:
        for arch in args.arch:
            a = bench_arch(arch, samples, aug, args, cache_root)
            res["results"].append(a)
            r = a["images_per_s"]
            print(f"{arch}: {a['images']} images; " + ", ".join(f"{k} {r[k]['median']:.0f}/s" for k in MODES)
                  + f"; disk/memory {a['ratio_disk_vs_memory']:.2f}x, disk/decode {a['ratio_disk_vs_decode']:.2f}x; "
                  f"builds {a['build_s']}; JPEG reads on second open: {a['jpeg_reads_on_second_open']}", flush=True)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(res, indent=1, allow_nan=False) + "\n")
        out.with_suffix(".md").write_text(to_markdown(res))
        print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
