"""Training samples from recordings: camera choice, split by time, decode-once cache, augmentation.

- Each JPEG is decoded ONCE with models.core.preprocess.read_image and cropped/resized with
  crop_resize into one uint8 array (N, h, w, 3) (about 40 KB per LaksNet image); batches become
  float only at the end, through to_input_tensor. `cache=False` decodes per sample instead
  (benchmarks/bench_train_cache.py compares the two). With `cache_dir`, the decoded images are
  kept on disk instead (models.training.cache: memory-mapped, keyed by preprocessing spec and image hash),
  so they need not fit in RAM and the next run decodes nothing.
- Side cameras: the left image is labelled steering + correction, the right one steering -
  correction (seen from the left camera, the car must steer right to get back to the center).
- Labels anchored on the road (`road=` in make_samples, `--label-anchor road` in training): where
  a frame's road-relative pose is known (REC/road.json, written by the built-in simulator's
  recorder as exact truth and by the road estimator models.evaluation.road for Unity recordings: one object
  per CSV row with `image`, `offset_m`, `heading_rad`, `road_width_m`, `confidence`), the center
  image is labelled with the steering that brings the car back to the road's centre line,
  corrective_steering(feed-forward, offset, heading), the side cameras with their offset added
  (geometric, whatever --side-labels says), and each synthesized view with its own shift added
  (models.training.augment.Anchor). The feed-forward is the driver's (smoothed) steering. Frames without
  truth keep the driver-anchored labels (`road_unknown="driver"`) or are left out ("drop").
- Split by time: neighbouring frames at 15 Hz are near-duplicates, so a random split leaks.
  split_by_time cuts each recording into contiguous blocks of `block_rows` rows, sends every
  k-th block (k = round(1 / val_fraction)) to validation and drops `guard_rows` training rows
  on each side of every validation block.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from models.training.augment import Anchor, AugmentConfig, anchor_pose, anchored_steering, augment_with_pose
from models.evaluation.camera import UNITY_CAMERA, UNITY_WHEELBASE_M
from models.core.preprocess import ImageDecodeError, PreprocessSpec, crop_resize, read_image
from models.recordings.drivelog import RecordingRow
from models.core.vehicle import corrective_steering

log = logging.getLogger(__name__)

DEFAULT_SMOOTH_WINDOW = 5
ROAD_JSON_NAME = "road.json"
LABEL_ANCHORS = ("driver", "road")
ROAD_UNKNOWN_POLICIES = ("driver", "drop")   # frames without road truth: today's labels, or left out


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
    anchor: Anchor | None = None     # the image's pose relative to the road centre (road-anchored labels)
    view: tuple[float, float] | None = None   # a fixed view to synthesize (lateral m, yaw rad; models.training.dagger)


@dataclass(frozen=True)
class RoadPose:
    """A frame's center camera relative to the road centre (one road.json entry)."""
    offset_m: float           # + = right of the centre line
    heading_rad: float        # + = yawed right of the road direction
    road_width_m: float | None = None
    confidence: float = 1.0


def read_road_json(path: str | Path, rows: list[RecordingRow] | None = None,
                   min_confidence: float = 0.0) -> dict[int, RoadPose | None]:
    """road.json -> {CSV row index: RoadPose, or None where the pose is unknown}.

    With `rows` (the recording's rows), each row's center file name must match the entry at its
    row index: a road.json of another recording, or of one appended to since, is an error, not a
    silent mislabelling. Entries with offset_m or heading_rad null, or a confidence below
    min_confidence, are unknown."""
    path = Path(path)
    try:
        entries = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read road truth ({exc})") from None
    if not isinstance(entries, list):
        raise ValueError(f"{path}: road truth must be a JSON list (one object per CSV row)")
    if rows is not None:
        last = max((r.row_index for r in rows), default=-1)
        if last >= len(entries):
            raise ValueError(f"{path}: {len(entries)} entries, but the recording has row {last}")
        for r in rows:
            name = entries[r.row_index].get("image") if isinstance(entries[r.row_index], dict) else None
            if name is not None and Path(str(name).replace("\\", "/")).name != r.center.name:
                raise ValueError(f"{path}: entry {r.row_index} is {name}, the CSV row is {r.center.name}")
    poses: dict[int, RoadPose | None] = {}
    for i, e in enumerate(entries):
        pose = None
        if isinstance(e, dict) and e.get("offset_m") is not None and e.get("heading_rad") is not None:
            conf = float(e.get("confidence", 1.0) or 0.0)
            if conf >= min_confidence:
                pose = RoadPose(float(e["offset_m"]), float(e["heading_rad"]),
                                None if e.get("road_width_m") is None else float(e["road_width_m"]), conf)
        poses[i] = pose
    return poses


def road_truth(recordings, road_json: list[str] | None = None,
               min_confidence: float = 0.0) -> dict[tuple[str, int], RoadPose | None]:
    """{(recording name, row index): RoadPose or None} for recordings (models.recordings.drivelog.Recording).
    road_json: one path per recording, in order; by default each recording's own REC/road.json.
    Poses less confident than min_confidence are unknown (None).
    A recording without one contributes unknown rows (with a warning)."""
    road_json = list(road_json or [])
    if road_json and len(road_json) != len(recordings):
        raise ValueError(f"--road-json: {len(road_json)} files for {len(recordings)} recordings (one per --data)")
    names = [rec.name for rec in recordings]
    if len(set(names)) != len(names):
        raise ValueError("road-anchored labels need recordings with distinct folder names")
    out: dict[tuple[str, int], RoadPose | None] = {}
    for j, rec in enumerate(recordings):
        path = Path(road_json[j]) if road_json else rec.root / ROAD_JSON_NAME
        if not path.exists():
            if road_json:
                raise ValueError(f"{path}: no such road truth file")
            log.warning("%s has no %s: its frames have no road truth", rec.root, ROAD_JSON_NAME)
            continue
        poses = read_road_json(path, rec.rows, min_confidence)
        known = 0
        for r in rec.rows:
            out[(rec.name, r.row_index)] = poses.get(r.row_index)
            known += poses.get(r.row_index) is not None
        log.info("%s: road truth for %d of %d rows", rec.name, known, len(rec.rows))
    return out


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
                 return_distance_m: float | None = None,
                 road: dict[tuple[str, int], RoadPose | None] | None = None,
                 road_unknown: str = "driver",
                 road_unknown_by_recording: dict[str, str] | None = None) -> list[Sample]:
    """Samples for rows: the center image, plus left/right with +-correction when asked.

    With side_offset_m and return_distance_m the side labels are geometric instead: the
    left/right cameras are the center one moved side_offset_m sideways, so their label is the
    steering that brings a car standing there back to the path within return_distance_m
    (models.core.vehicle.corrective_steering, the viewpoint augmentation's rule).

    With `road` (road_truth()), rows whose road pose is known are labelled toward the road's
    centre line (see the module docstring; side cameras at side_offset_m, default the calibrated
    camera's, returning within return_distance_m, default the augmentation's) and carry their
    Anchor for the views; rows without are labelled as today (road_unknown="driver") or left out
    ("drop"). road_unknown_by_recording overrides that policy for the recordings it names
    (`models.train --road-unknown-track jungle=drop` builds it from each recording's track).

    keep_zero_fraction < 1 drops that share of rows whose recorded steering is exactly 0
    (65-77 % of keyboard-driven rows), chosen reproducibly from `seed`.
    """
    by_recording = dict(road_unknown_by_recording or {})
    for policy in (road_unknown, *by_recording.values()):
        if policy not in ROAD_UNKNOWN_POLICIES:
            raise ValueError(f"road_unknown must be one of {ROAD_UNKNOWN_POLICIES}, got {policy!r}")
    rng = np.random.default_rng(seed)
    out: list[Sample] = []
    anchor_side_m = side_offset_m if side_offset_m is not None else UNITY_CAMERA.side_offset_m
    anchor_distance_m = return_distance_m if return_distance_m is not None else AugmentConfig().return_distance_m
    for r in rows:
        if r.steering == 0.0 and keep_zero_fraction < 1.0 and rng.random() >= keep_zero_fraction:
            continue
        pose = road.get((r.recording, r.row_index)) if road is not None else None
        if road is not None and pose is None and by_recording.get(r.recording, road_unknown) == "drop":
            continue
        if pose is not None:
            for cam, path, shift in (("center", r.center, 0.0), ("left", r.left, -anchor_side_m),
                                     ("right", r.right, anchor_side_m)):
                if path is None or (cam != "center" and not side_cameras):
                    continue
                a = Anchor(float(r.steering), pose.offset_m + shift, pose.heading_rad)
                out.append(Sample(path, anchored_steering(a, return_distance_m=anchor_distance_m), cam,
                                  r.recording, r.row_index, a))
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
                 cache_verify: str = "full", with_pose: bool = False):
        self.spec = spec
        self.with_pose = with_pose
        self.augment_cfg = augment_cfg if augment_cfg is not None else AugmentConfig.none()
        self.seed = seed
        self.epoch = 0
        self.cached = cache
        self.frame_to_model_x = spec.input_hw[1] / (spec.crop_right - spec.crop_left)
        if cache and cache_dir is not None:
            from models.training.cache import FrameCache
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
        self.anchors = [s.anchor for s in samples] if any(s.anchor is not None for s in samples) else None
        self.views = [s.view for s in samples] if any(s.view is not None for s in samples) else None

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __getitem__(self, i: int) -> tuple[torch.Tensor, ...]:
        """(image, steering), and with `with_pose` the image's pose relative to the road centre,
        float32 (lateral m, yaw rad), NaN where it is not known (models.training.augment.augment_with_pose)."""
        img = self.images[i] if self.cached else load_model_image(self.samples[i].path, self.spec)
        steering = float(self.steering[i])
        anchor = self.anchors[i] if self.anchors is not None else None
        pose = anchor_pose(anchor)
        view = self.views[i] if self.views is not None else None
        if self.augment_cfg.enabled or view is not None:
            rng = np.random.default_rng((self.seed, self.epoch, i))
            img, steering, pose = augment_with_pose(img, steering, self.augment_cfg, rng, self.frame_to_model_x,
                                                    self.spec.color_space, self.spec, anchor, view)
        out = (torch.from_numpy(np.ascontiguousarray(img)), torch.tensor(steering, dtype=torch.float32))
        if not self.with_pose:
            return out
        return out + (torch.tensor(pose if pose is not None else (math.nan, math.nan), dtype=torch.float32),)
