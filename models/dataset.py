"""Training samples from recordings: camera choice, split by time, decode-once cache, augmentation.

- Each JPEG is decoded ONCE with models.preprocess.read_image and cropped/resized with
  crop_resize into one uint8 array (N, h, w, 3) (about 40 KB per LaksNet image); batches become
  float only at the end, through to_input_tensor. `cache=False` decodes per sample instead
  (benchmarks/bench_train_cache.py compares the two). With `cache_dir`, the decoded images are
  kept on disk instead (models.cache: memory-mapped, keyed by preprocessing spec and image hash),
  so they need not fit in RAM and the next run decodes nothing.
- Side cameras: the left image is labelled steering + correction, the right one steering -
  correction (seen from the left camera, the car must steer right to get back to the center).
- Split by time: neighbouring frames at 15 Hz are near-duplicates, so a random split leaks.
  split_by_time cuts each recording into contiguous blocks of `block_rows` rows, sends every
  k-th block (k = round(1 / val_fraction)) to validation and drops `guard_rows` training rows
  on each side of every validation block.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from models.augment import AugmentConfig, augment
from models.camera import UNITY_WHEELBASE_M
from models.preprocess import ImageDecodeError, PreprocessSpec, crop_resize, read_image
from models.recordings import RecordingRow
from models.vehicle import corrective_steering

log = logging.getLogger(__name__)

DEFAULT_SMOOTH_WINDOW = 5


def smooth_steering(values, window_rows: int = DEFAULT_SMOOTH_WINDOW) -> np.ndarray:
    """Centered moving average over window_rows rows (odd; edges use the rows available)."""
    values = np.asarray(values, np.float64)
    if window_rows <= 1 or values.size == 0:
        return values.copy()
    if window_rows % 2 == 0:
        raise ValueError(f"smooth window must be odd, got {window_rows}")
    half = window_rows // 2
    csum = np.concatenate([[0.0], np.cumsum(values)])
    idx = np.arange(values.size)
    lo = np.maximum(idx - half, 0)
    hi = np.minimum(idx + half + 1, values.size)
    return (csum[hi] - csum[lo]) / (hi - lo)


def smooth_rows(rows: list[RecordingRow], window_rows: int) -> list[RecordingRow]:
    """The rows of ONE recording with steering replaced by its centered moving average.

    Keyboard driving records steering as short spikes between zeros; the local mean is a
    better label for "what steering does this view call for" (optional training label).
    """
    if window_rows <= 1:
        return list(rows)
    smoothed = smooth_steering([r.steering for r in rows], window_rows)
    return [dataclasses.replace(r, steering=float(s)) for r, s in zip(rows, smoothed)]


@dataclass(frozen=True)
class Sample:
    path: Path
    steering: float
    camera: str
    recording: str
    row_index: int


def split_by_time(rows: list[RecordingRow], val_fraction: float, block_rows: int = 100,
                  guard_rows: int = 5) -> tuple[list[RecordingRow], list[RecordingRow]]:
    """Split ONE recording's rows (in time order) into contiguous train/val blocks."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if val_fraction == 0.0 or not rows:
        return list(rows), []
    n = len(rows)
    k = max(2, round(1.0 / val_fraction))
    block_rows = max(1, min(block_rows, n // k if n >= k else 1))
    n_blocks = (n + block_rows - 1) // block_rows
    is_val = np.zeros(n, bool)
    # Blocks k//2, k//2 + k, ...: validation comes from the middle of the recording too, not only its end.
    for b in range(k // 2, n_blocks, k):
        is_val[b * block_rows:(b + 1) * block_rows] = True
    if not is_val.any():
        is_val[n - max(1, int(n * val_fraction)):] = True
    near_val = is_val.copy()
    for g in range(1, guard_rows + 1):
        near_val[g:] |= is_val[:-g]
        near_val[:-g] |= is_val[g:]
    train = [r for r, v, nv in zip(rows, is_val, near_val) if not nv]
    val = [r for r, v in zip(rows, is_val) if v]
    return train, val


def make_samples(rows: list[RecordingRow], steering_correction: float = 0.0,
                 side_cameras: bool = True, keep_zero_fraction: float = 1.0,
                 seed: int = 0, side_offset_m: float | None = None,
                 return_distance_m: float | None = None) -> list[Sample]:
    """Samples for rows: the center image, plus left/right with +-correction when asked.

    With side_offset_m and return_distance_m the side labels are geometric instead: the
    left/right cameras are the center one moved side_offset_m sideways, so their label is the
    steering that brings a car standing there back to the path within return_distance_m
    (models.vehicle.corrective_steering, the viewpoint augmentation's rule).

    keep_zero_fraction < 1 drops that share of rows whose recorded steering is exactly 0
    (65-77 % of keyboard-driven rows), chosen reproducibly from `seed`.
    """
    rng = np.random.default_rng(seed)
    out: list[Sample] = []
    for r in rows:
        if r.steering == 0.0 and keep_zero_fraction < 1.0 and rng.random() >= keep_zero_fraction:
            continue
        out.append(Sample(r.center, r.steering, "center", r.recording, r.row_index))
        if side_cameras:
            if side_offset_m is not None and return_distance_m is not None:
                left = corrective_steering(r.steering, -side_offset_m, 0.0, UNITY_WHEELBASE_M, return_distance_m)
                right = corrective_steering(r.steering, side_offset_m, 0.0, UNITY_WHEELBASE_M, return_distance_m)
            else:
                left = float(np.clip(r.steering + steering_correction, -1, 1))
                right = float(np.clip(r.steering - steering_correction, -1, 1))
            if r.left is not None:
                out.append(Sample(r.left, left, "left", r.recording, r.row_index))
            if r.right is not None:
                out.append(Sample(r.right, right, "right", r.recording, r.row_index))
    return out


def load_model_image(path: Path, spec: PreprocessSpec) -> np.ndarray:
    """One image file -> uint8 (h, w, 3) model image, through the project's only decoder."""
    return crop_resize(read_image(path), spec)


def build_cache(paths: list[Path], spec: PreprocessSpec, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Decode and preprocess every image once -> (uint8 (N, h, w, 3), bool ok mask)."""
    h, w = spec.input_hw
    cache = np.zeros((len(paths), h, w, 3), np.uint8)
    ok = np.ones(len(paths), bool)
    for i, p in enumerate(tqdm(paths, desc="decoding frames", unit="img", disable=not progress)):
        try:
            cache[i] = load_model_image(p, spec)
        except (ImageDecodeError, OSError) as exc:
            ok[i] = False
            log.warning("skipping %s: %s", p, exc)
    return cache, ok


class SteeringDataset(Dataset):
    """(uint8 (h, w, 3) image tensor, float32 steering) pairs; augmentation is per sample.

    Augmentation randomness comes from (seed, epoch, index), so it is reproducible and the
    same whatever the number of DataLoader workers or DDP processes.
    """

    def __init__(self, samples: list[Sample], spec: PreprocessSpec, augment_cfg: AugmentConfig | None = None,
                 seed: int = 0, cache: bool = True, progress: bool = False, cache_dir: str | Path | None = None,
                 cache_verify: str = "full"):
        self.spec = spec
        self.augment_cfg = augment_cfg if augment_cfg is not None else AugmentConfig.none()
        self.seed = seed
        self.epoch = 0
        self.cached = cache
        self.frame_to_model_x = spec.input_hw[1] / (spec.crop_right - spec.crop_left)
        if cache and cache_dir is not None:
            from models.cache import FrameCache
            store, ok = FrameCache(cache_dir, spec, verify=cache_verify).load([s.path for s in samples], progress)
            self.images = store.take(np.flatnonzero(ok))
            samples = [s for s, good in zip(samples, ok) if good]
        elif cache:
            images, ok = build_cache([s.path for s in samples], spec, progress=progress)
            self.images = images[ok]
            samples = [s for s, good in zip(samples, ok) if good]
        else:
            self.images = None
        self.samples = samples
        self.steering = np.array([s.steering for s in samples], np.float32)

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        img = self.images[i] if self.cached else load_model_image(self.samples[i].path, self.spec)
        steering = float(self.steering[i])
        if self.augment_cfg.enabled:
            rng = np.random.default_rng((self.seed, self.epoch, i))
            img, steering = augment(img, steering, self.augment_cfg, rng, self.frame_to_model_x,
                                    self.spec.color_space, self.spec)
        return torch.from_numpy(np.ascontiguousarray(img)), torch.tensor(steering, dtype=torch.float32)
