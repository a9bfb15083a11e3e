"""RoadNet taught by the camera rig itself: the three recording cameras of one row must read the
road 0.806 m apart (left) and 0.825 m apart (right), with one heading (`--rig-weight`).

Why: RoadNet's teacher (the line estimator, models.evaluation.road) is confident on a fifth of
the jungle's rows, and the net's jungle misses are biases of scale (the side offsets read ~13 %
too large on one road, too small on others: docs/closedloop.md). The rig's geometry needs no
teacher: on every row with all three frames, whatever the road, left - centre = -0.806 m and
right - centre = +0.825 m (the simulator's prefab, UNITY_CAMERA.camera_offset_m), and the three
cameras share the car's heading (they have one orientation). So the rig teaches the lateral
scale on the rows the teacher cannot read, beside the teacher's loss on the rows it can.

One row's three images get the same synthesized view (a sideways shift moves the whole rig; a yaw
about each camera leaves each camera's offset and adds the same angle to each heading), their
own photometric augmentation, and the same mirror flip, which turns the offsets' differences'
signs (a mirrored left camera stands 0.806 m right of the mirrored centre one) and keeps the
headings equal. The loss is a Huber loss on the two differences (m) and the two heading
differences (x RoadNet's HEADING_SCALE, passed in), with the supervised loss's delta.

benchmarks/road_validation.py checks the held-out recordings' side cameras, which this never sees.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import Dataset

from models.core.preprocess import PreprocessSpec
from models.evaluation.camera import UNITY_CAMERA, warp_model_image
from models.training.augment import photometric_only


def rig_rows(rows) -> list:
    """The rows that have both side frames (every row has its centre one)."""
    return [r for r in rows if r.left is not None and r.right is not None]


def rig_targets(flipped: bool, camera=UNITY_CAMERA) -> tuple[float, float]:
    """(left - centre, right - centre) offsets (m) of one row's readings; mirrored: their negatives."""
    d = (camera.camera_offset_m("left"), camera.camera_offset_m("right"))
    return (-d[0], -d[1]) if flipped else d


def augment_rig(images: list[np.ndarray], cfg, rng: np.random.Generator, spec: PreprocessSpec,
                camera=UNITY_CAMERA) -> tuple[list[np.ndarray], bool]:
    """One row's (left, centre, right) model images with one synthesized view and one flip
    (cfg: models.evaluation.road_net.PoseAugment), each with its own photometric draw; returns
    the images and whether they were mirrored."""
    if cfg.view_prob > 0 and rng.random() < cfg.view_prob:
        lat = rng.uniform(-cfg.view_lateral_m, cfg.view_lateral_m)
        yaw = rng.uniform(-cfg.view_yaw_rad, cfg.view_yaw_rad)
        images = [warp_model_image(img, spec, camera, lat, yaw) for img in images]
    images = [photometric_only(img, cfg.photometric, rng, spec) for img in images]
    flipped = bool(cfg.flip_prob > 0 and rng.random() < cfg.flip_prob)
    if flipped:
        images = [np.ascontiguousarray(img[:, ::-1]) for img in images]
    return images, flipped


class RigDataset(Dataset):
    """(uint8 (3, h, w, 3) left/centre/right model images, float32 [left - centre, right - centre]
    offsets the readings must show) of recording rows (rig_rows); no road truth needed."""

    def __init__(self, rows, spec: PreprocessSpec, augment_cfg, seed: int = 0, cache_dir=None,
                 progress: bool = False):
        from models.training.cache import FrameCache, default_cache_dir
        rows = rig_rows(rows)
        paths = [p for r in rows for p in (r.left, r.center, r.right)]
        store, ok = FrameCache(cache_dir or default_cache_dir(), spec).load(paths, progress)
        ok3 = ok.reshape(-1, 3).all(axis=1)
        keep = np.flatnonzero(np.repeat(ok3, 3))
        self.images = store.take(keep)
        self.rows = [r for r, good in zip(rows, ok3) if good]
        self.spec, self.augment_cfg, self.seed, self.epoch = spec, augment_cfg, seed, 0

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int):
        images = [np.asarray(self.images[3 * i + k]) for k in range(3)]
        flipped = False
        if self.augment_cfg is not None:
            rng = np.random.default_rng((self.seed, self.epoch, i, 7))
            images, flipped = augment_rig(images, self.augment_cfg, rng, self.spec)
        return (torch.from_numpy(np.stack([np.ascontiguousarray(im) for im in images])),
                torch.tensor(rig_targets(flipped), dtype=torch.float32))


def rig_loss(out: torch.Tensor, target: torch.Tensor, heading_scale: float, huber_delta: float = 0.3) -> torch.Tensor:
    """out: RoadNet outputs of B rows' images in (left, centre, right) order, (3B, >= 2);
    target: (B, 2) offset differences. Huber on the offset differences' errors and on the heading
    differences x heading_scale (RoadNet's HEADING_SCALE: its loss weighs 1 m like 1/scale rad)."""
    o = out[:, :2].reshape(-1, 3, 2)
    d_off = torch.stack([o[:, 0, 0] - o[:, 1, 0], o[:, 2, 0] - o[:, 1, 0]], dim=1)
    d_hdg = torch.stack([o[:, 0, 1] - o[:, 1, 1], o[:, 2, 1] - o[:, 1, 1]], dim=1) * heading_scale
    zero = torch.zeros_like(d_hdg)
    return (nn.functional.huber_loss(d_off, target, delta=huber_delta)
            + nn.functional.huber_loss(d_hdg, zero, delta=huber_delta))
