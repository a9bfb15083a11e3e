"""Training input pipeline: images/s with the decode-once cache vs decoding every JPEG per sample.

    python benchmarks/bench_train_cache.py [--data REC ...] [--arch laksnet] [--repeats 5] [--threads 1]

Both sides do the same work per sample except the decode: augmentation (models.augment
defaults), batching (batch 32) and to_input_tensor, as one training epoch's data loading does
(no model). One process, run side by side, alternating; medians of --repeats epochs.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.augment import AugmentConfig  # noqa: E402
from models.dataset import SteeringDataset, make_samples  # noqa: E402
from models.preprocess import to_input_tensor  # noqa: E402
from models.recordings import combine, read_recordings  # noqa: E402
from models.registry import get_preprocess  # noqa: E402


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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", default=[str(ROOT / "tests" / "fixtures" / "lake_a_40")])
    p.add_argument("--arch", default="laksnet")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-augment", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    spec = get_preprocess(args.arch)
    samples = make_samples(combine(read_recordings(args.data)), steering_correction=0.2)
    aug = AugmentConfig.none() if args.no_augment else AugmentConfig()
    t0 = time.perf_counter()
    cached = SteeringDataset(samples, spec, aug, cache=True)
    build_s = time.perf_counter() - t0
    fresh = SteeringDataset(samples, spec, aug, cache=False)
    rates = {"cached": [], "decode per sample": []}
    for r in range(args.repeats):
        rates["cached"].append(epoch_images_per_s(cached, spec, args.batch_size, r))
        rates["decode per sample"].append(epoch_images_per_s(fresh, spec, args.batch_size, r))
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(f"{len(samples)} images ({args.arch}, {spec.input_hw[1]}x{spec.input_hw[0]}, augmentation "
          f"{'off' if args.no_augment else 'on'}), {args.repeats} epochs each, {args.threads} torch thread(s)")
    print(f"cache build (decode once): {build_s:.2f} s = {len(samples) / build_s:.0f} images/s, "
          f"{cached.images.nbytes / 2**20:.1f} MiB")
    for k, v in rates.items():
        print(f"{k:>18}: median {med[k]:8.0f} images/s  (min {min(v):.0f}, max {max(v):.0f})")
    print(f"ratio cached / decode per sample: {med['cached'] / med['decode per sample']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
