"""A learned road reader: the camera's offset from the road's centre line and its heading, read
from one camera frame by a small CNN (RoadNet), with how sure it is.

    python -m models.road_net train --data REC ... --road-json JSON ... --out checkpoints/road_net.pt
    python -m models.road REC --estimator net [--road-net checkpoints/road_net.pt] --json OUT

Why: the line estimator (models.evaluation.road) reads most frames to a few centimetres but
misreads some stretches the same way frame after frame (a pale shoulder's outer line taken for the
edge, curbs, bends), which its time filter cannot average away. RoadNet sees the whole picture.

Its training truth, and why it is honest:
- the line estimator's smoothed readings where they are confident (`--min-confidence`, default
  0.8) on the training recordings only (never the held-out ones the validation reads);
- the left and right cameras of the same rows, labelled with the centre's reading plus the
  cameras' known offsets (-0.806 m / +0.825 m, the simulator's prefab): real views at exactly
  known relative positions;
- views synthesized sideways and in yaw (models.evaluation.camera.warp_model_image, the same
  ground-plane geometry the closed loop drives on) with the shift added to the label exactly;
- mirrored views: offset -> -offset, heading -> -heading - 2 x the camera's own yaw (a mirrored
  frame is a view from a camera yawed the other way).
The mean is fitted with a Huber loss (robust to the teacher's own misreads); two more outputs,
fitted with a Gaussian negative log-likelihood on the detached mean, say how far off the reading
is likely to be (its standard deviation in m and rad). `read_frames_net` turns that into the
reading's weight in the same time filter as the line readings (models.evaluation.road.smooth),
and frames it is unsure of (sd > NET_UNKNOWN_SD_M) into unknown readings.

The input is the LaksNet model image (rows 65-135 of the frame, 66x200, RGB: 2.4 to ~25 m of road
ahead), so training reads the same decoded-frame cache as models.train.

Accuracy (benchmarks/road_validation.py --estimator net, docs/closedloop.md): checkpoints/road_net.pt,
trained on centre frames only with both tracks weighed the same (--balance-tracks), reads the
held-out lake recordings' side cameras to a median of 0.059 m and a 90th percentile of 0.24 m at
84 % coverage, the jungle's to 0.12 / 0.45 m at 71 % (0.095 / 0.32 m at 49 % with confidence
>= 0.7); the line estimator reads 0.099 / 0.71 m at 75 % and 0.14 / 0.47 m at 53 %. The first
shipped net, checkpoints/road_net_v2c.pt (unbalanced: 0.053 / 0.30 m at 88 % on the lake, 0.18 /
0.44 m at 42 % on the jungle), is kept for the results made with it.
Read with its mirror image (--road-mirror, MirroredRoadNet) and smoothed by the filter for
curving roads (--road-filter curves, models.evaluation.road_filter.ROAD_FILTERS), the same net
reads the lake to 0.043 / 0.11 m at 79 % and the jungle to 0.10 / 0.34 m at 64 % (its two-lane
recordings 15 and 16 to 0.08-0.09 / 0.22-0.23 m at 50-52 %).
checkpoints/road_net_rig.pt adds the side cameras of its training rows and the camera rig's loss
(--rig-weight, models.evaluation.road_net_rig); read the same way it reads the held-out lake to
0.026 / 0.079 m at 85 % and every jungle row to 0.089 / 0.28 m at 61 % (0.081 / 0.252 m at 50 %
with confidence >= 0.7). checkpoints/road_net_rig10.pt is the same recipe trained 10 epochs: every
held-out lake row to 0.021 / 0.061 m at 89 %, the jungle's two held-out drivers to 0.051 / 0.223 m
at 61 % (docs/closedloop.md, "RoadNet taught by the camera rig"). Neither is the default, so the
truth caches made with road_net.pt reproduce. Several checkpoints read as one: EnsembleRoadNet.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader, Dataset

from models.core.checkpoint import load_data_only, plain_data
from models.core.laksnet import LAKSNET_PREPROCESS
from models.core.preprocess import PreprocessSpec, crop_resize, to_input_tensor
from models.evaluation.camera import UNITY_CAMERA, warp_model_image
from models.evaluation.road_net_rig import RigDataset, rig_loss
from models.recordings.data import balanced_tracks
from models.training.augment import AugmentConfig, photometric_only

log = logging.getLogger(__name__)

ROAD_NET_PREPROCESS = LAKSNET_PREPROCESS
HEADING_SCALE = 10.0        # heading (rad) x this in the loss: 0.1 rad weighs like 1 m
NET_UNKNOWN_SD_M = 0.5      # a frame whose predicted offset sd is larger is an unknown reading
NET_REFERENCE_SD_M = 0.10   # a reading this sure gets the time filter's full weight (its position_sd_m)
MIN_LOG_SD, MAX_LOG_SD = -6.0, 2.0


class RoadNet(nn.Module):
    """66x200 RGB model image -> (offset_m, heading_rad, log sd offset, log sd heading x HEADING_SCALE,
    road_width_m)."""

    def __init__(self, input_hw: tuple[int, int] = ROAD_NET_PREPROCESS.input_hw, outputs: int = 5):
        super().__init__()
        self.outputs = outputs
        layers: list[nn.Module] = []
        in_ch = 3
        for out_ch, k, s in ((24, 5, 2), (36, 5, 2), (48, 5, 2), (64, 3, 1), (64, 3, 1)):
            layers += [nn.Conv2d(in_ch, out_ch, k, s, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True)]
            in_ch = out_ch
        self.features = nn.Sequential(*layers)
        with torch.no_grad():
            n_flat = self.features(torch.zeros(1, 3, *input_hw)).numel()
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(n_flat, 100), nn.ReLU(inplace=True), nn.Linear(100, outputs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


# --- training data --------------------------------------------------------------------------------

@dataclass(frozen=True)
class PoseAugment:
    view_prob: float = 0.7          # synthesized view (sideways and yaw), label shifted exactly
    view_lateral_m: float = 1.5
    view_yaw_rad: float = 0.12
    flip_prob: float = 0.5
    # training's photometric defaults (models.training.augment); its geometric ones are not used
    photometric: AugmentConfig = dataclasses.field(default_factory=lambda: AugmentConfig(flip_prob=0.0, view_prob=0.0))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def augment_pose(img: np.ndarray, offset_m: float, heading_rad: float, cfg: PoseAugment,
                 rng: np.random.Generator, spec: PreprocessSpec, camera=UNITY_CAMERA
                 ) -> tuple[np.ndarray, float, float]:
    """A random view of a model image and its exact road-relative pose (see the module docstring)."""
    if cfg.view_prob > 0 and rng.random() < cfg.view_prob:
        lat = rng.uniform(-cfg.view_lateral_m, cfg.view_lateral_m)
        yaw = rng.uniform(-cfg.view_yaw_rad, cfg.view_yaw_rad)
        img = warp_model_image(img, spec, camera, lat, yaw)
        offset_m, heading_rad = offset_m + lat, heading_rad + yaw
    img = photometric_only(img, cfg.photometric, rng, spec)
    if cfg.flip_prob > 0 and rng.random() < cfg.flip_prob:
        img = np.ascontiguousarray(img[:, ::-1])
        offset_m, heading_rad = -offset_m, -heading_rad - 2.0 * camera.yaw_rad
    return img, offset_m, heading_rad


class RoadPoseDataset(Dataset):
    """(uint8 image, float32 [offset_m, heading_rad, road_width_m or NaN]) of training samples
    (models.training.dataset.make_samples) whose row has a road pose in `road`
    (models.training.dataset.road_truth): a side camera's offset is the row's plus that camera's
    known offset (UNITY_CAMERA.camera_offset_m)."""

    def __init__(self, samples, road: dict, spec: PreprocessSpec, augment_cfg: PoseAugment | None, seed: int = 0,
                 cache_dir: str | Path | None = None, progress: bool = False):
        from models.training.cache import FrameCache, default_cache_dir
        samples = [s for s in samples if road.get((s.recording, s.row_index)) is not None]
        store, ok = FrameCache(cache_dir or default_cache_dir(), spec).load([s.path for s in samples], progress)
        self.images = store.take(np.flatnonzero(ok))
        self.samples = [s for s, good in zip(samples, ok) if good]
        poses = [road[(s.recording, s.row_index)] for s in self.samples]
        self.targets = np.array([[p.offset_m + UNITY_CAMERA.camera_offset_m(s.camera), p.heading_rad,
                                  np.nan if p.road_width_m is None else p.road_width_m]
                                 for s, p in zip(self.samples, poses)], np.float32).reshape(-1, 3)
        self.spec, self.augment_cfg, self.seed, self.epoch = spec, augment_cfg, seed, 0

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int):
        img = np.asarray(self.images[i])
        off, hdg, width = (float(v) for v in self.targets[i])
        if self.augment_cfg is not None:
            rng = np.random.default_rng((self.seed, self.epoch, i))
            img, off, hdg = augment_pose(img, off, hdg, self.augment_cfg, rng, self.spec)
        return torch.from_numpy(np.ascontiguousarray(img)), torch.tensor([off, hdg, width], dtype=torch.float32)


def pose_loss(out: torch.Tensor, target: torch.Tensor, huber_delta: float = 0.3) -> torch.Tensor:
    """Huber on the mean (offset m, heading x HEADING_SCALE) + Gaussian NLL of the detached mean's
    error under the predicted sd (so the sd learns how wrong the mean is, without pulling it), +
    Huber on the road width where the target has one (target column 2, NaN: unknown)."""
    scale = torch.tensor([1.0, HEADING_SCALE], device=out.device)
    mu, y = out[:, :2] * scale, target[:, :2] * scale
    log_sd = out[:, 2:4].clamp(MIN_LOG_SD, MAX_LOG_SD)
    huber = nn.functional.huber_loss(mu, y, delta=huber_delta)
    nll = (0.5 * ((mu.detach() - y) / log_sd.exp()) ** 2 + log_sd).mean()
    loss = huber + 0.1 * nll
    if out.shape[1] > 4 and target.shape[1] > 2:
        has_width = torch.isfinite(target[:, 2])
        if bool(has_width.any()):
            loss = loss + 0.1 * nn.functional.huber_loss(out[has_width, 4], target[has_width, 2], delta=1.0)
    return loss


# --- the checkpoint -------------------------------------------------------------------------------

DEFAULT_ROAD_NET = Path(__file__).resolve().parents[2] / "checkpoints" / "road_net.pt"


def save_road_net(model: RoadNet, path: str | Path, provenance: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"kind": "road_net", "outputs": model.outputs, "state_dict": model.state_dict(),
                "preprocess": dataclasses.asdict(ROAD_NET_PREPROCESS), "provenance": plain_data(provenance)}, tmp)
    tmp.replace(path)


class MirroredRoadNet(nn.Module):
    """A RoadNet that reads every image twice, as it is and mirrored, and averages the two readings
    (test-time augmentation by the flip RoadNet is trained on, PoseAugment.flip_prob): the mirrored
    image's offset is -offset and its heading -heading - 2 x the camera's yaw, so
    offset = (a - b) / 2, heading = (a + (-b - 2 yaw)) / 2, and each sd the root mean square of the
    two. Its outputs are RoadNet's, so every reader of RoadNet reads it unchanged; it costs two
    forward passes. benchmarks/road_validation.py --road-mirror measures what it buys."""

    def __init__(self, net: RoadNet, camera_yaw_rad: float = UNITY_CAMERA.yaw_rad):
        super().__init__()
        self.net, self.outputs, self.camera_yaw_rad = net, net.outputs, camera_yaw_rad
        self.provenance = {**getattr(net, "provenance", {}), "mirror_read": True}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = self.net(x), self.net(torch.flip(x, dims=[3]))
        out = (a + b) / 2                                   # the road width, where there is one
        out[:, 0] = (a[:, 0] - b[:, 0]) / 2
        out[:, 1] = (a[:, 1] - b[:, 1]) / 2 - self.camera_yaw_rad
        log_sd_a, log_sd_b = a[:, 2:4].clamp(MIN_LOG_SD, MAX_LOG_SD), b[:, 2:4].clamp(MIN_LOG_SD, MAX_LOG_SD)
        out[:, 2:4] = 0.5 * torch.log((torch.exp(2 * log_sd_a) + torch.exp(2 * log_sd_b)) / 2)
        return out


class EnsembleRoadNet(nn.Module):
    """Several RoadNets read as one: the mean of their offsets, headings and road widths, and as sd
    the spread a deep ensemble predicts, sqrt(mean of the members' variances + variance of their
    means), so that members which disagree make an unsure reading (a low confidence, or unknown in
    read_frames_net) even where each is sure of itself. Its outputs are RoadNet's, so every reader
    of RoadNet reads it unchanged; it costs one pass per member (two with the mirror read).
    benchmarks/road_validation.py --road-net A B measures what it buys."""

    def __init__(self, nets: list[nn.Module]):
        super().__init__()
        if len(nets) < 2:
            raise ValueError(f"an ensemble needs at least two RoadNets, got {len(nets)}")
        if len({n.outputs for n in nets}) != 1:
            raise ValueError("the ensemble's RoadNets must have the same outputs (road width or not)")
        self.nets, self.outputs = nn.ModuleList(nets), nets[0].outputs
        self.provenance = {"ensemble": [getattr(n, "provenance", {}) for n in nets]}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = torch.stack([n(x) for n in self.nets])            # (members, N, outputs)
        out = outs.mean(0)
        scale = torch.tensor([1.0, HEADING_SCALE], device=x.device)
        mu = outs[:, :, :2] * scale                                 # the sd's units: m and rad x HEADING_SCALE
        var = torch.exp(2 * outs[:, :, 2:4].clamp(MIN_LOG_SD, MAX_LOG_SD)).mean(0) + mu.var(0, unbiased=False)
        out[:, 2:4] = 0.5 * torch.log(var)
        return out


def load_road_net(path: str | Path | list | tuple | None = None, device: str = "cpu", mirror: bool = False) -> nn.Module:
    """The RoadNet checkpoint at `path` (default checkpoints/road_net.pt), in eval mode; mirror: read
    through MirroredRoadNet (every image and its mirror image, averaged). A list of several paths
    loads each (each mirrored when mirror) and reads them as one EnsembleRoadNet."""
    if isinstance(path, (list, tuple)):
        if len(path) == 1:
            path = path[0]
        else:
            return EnsembleRoadNet([load_road_net(p, device, mirror) for p in path]).eval()
    path = Path(path) if path is not None else DEFAULT_ROAD_NET
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no RoadNet checkpoint (train one: python -m models.road_net train ...)")
    ck = load_data_only(path)      # data only: a file that would run code is refused, never run
    if not isinstance(ck, dict) or ck.get("kind") != "road_net":
        raise ValueError(f"{path} is not a RoadNet checkpoint (models.road_net)")
    if PreprocessSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in ck["preprocess"].items()}) != ROAD_NET_PREPROCESS:
        raise ValueError(f"{path} was trained on another input preprocessing than this RoadNet reads")
    model = RoadNet(outputs=int(ck.get("outputs", 4)))
    model.load_state_dict(ck["state_dict"])
    model.provenance = ck.get("provenance", {})
    model = model.to(device).eval()
    return MirroredRoadNet(model).eval() if mirror else model


# --- reading frames -------------------------------------------------------------------------------

@torch.no_grad()
def predict_model_images(model: RoadNet, images_u8: np.ndarray, batch: int = 256) -> np.ndarray:
    """uint8 (N, 66, 200, 3) model images -> (N, 5): offset_m, heading_rad, offset sd m, heading sd
    rad, road_width_m (NaN from a checkpoint without the width output)."""
    out = []
    for s in range(0, len(images_u8), batch):
        y = model(to_input_tensor(images_u8[s:s + batch], ROAD_NET_PREPROCESS)).double().numpy()
        sd = np.exp(np.clip(y[:, 2:4], MIN_LOG_SD, MAX_LOG_SD)) / np.array([1.0, HEADING_SCALE])
        width = y[:, 4:5] if y.shape[1] > 4 else np.full((len(y), 1), np.nan)
        out.append(np.concatenate([y[:, :2], sd, width], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 5))


def read_frames_net(frames, model: RoadNet) -> list[tuple[float, float, float | None, float] | None]:
    """Per-frame readings of 320x160 RGB frames (None: no frame) by RoadNet: (offset_m, heading_rad,
    road_width_m or None, confidence), or None where it is unsure (predicted offset sd over
    NET_UNKNOWN_SD_M). The confidence is the reading's weight in the time filter:
    (NET_REFERENCE_SD_M / predicted sd)^2, at most 1. models.evaluation.road.read_frames_by makes
    RoadPose readings of them."""
    idx = [i for i, f in enumerate(frames) if f is not None]
    out: list = [None] * len(frames)
    if not idx:
        return out
    pred = predict_model_images(model, np.stack([crop_resize(frames[i], ROAD_NET_PREPROCESS) for i in idx]))
    for i, (off, hdg, sd_off, _sd_hdg, width) in zip(idx, pred):
        if sd_off > NET_UNKNOWN_SD_M:
            continue
        out[i] = (float(off), float(hdg), round(float(width), 2) if math.isfinite(width) else None,
                  reading_weight(sd_off))
    return out


def reading_weight(sd_offset_m: float) -> float:
    """A reading's weight in the time filter, from RoadNet's predicted offset sd:
    (NET_REFERENCE_SD_M / sd)^2, at most 1 (its confidence in read_frames_net)."""
    return float(min(1.0, (NET_REFERENCE_SD_M / max(sd_offset_m, 1e-3)) ** 2))


# --- training -------------------------------------------------------------------------------------

def _epoch(model, loader, optimizer=None, scheduler=None, rig_batches=None, rig_weight: float = 0.0) -> dict:
    """One pass over `loader`; with rig_batches (an endless iterator of RigDataset batches), each
    training step also takes one rig batch, in the same forward pass, its loss weighed rig_weight."""
    training = optimizer is not None
    model.train(training)
    n, loss_sum, abs_err, rig_sum = 0, 0.0, np.zeros(2), 0.0
    with torch.set_grad_enabled(training):
        for images, target in loader:
            k = target.shape[0]
            if training and rig_batches is not None:
                rig_images, rig_target = next(rig_batches)
                both = torch.cat([images, rig_images.reshape(-1, *rig_images.shape[2:])])
                out_all = model(to_input_tensor(both, ROAD_NET_PREPROCESS))
                out, rig = out_all[:k], rig_loss(out_all[k:], rig_target, HEADING_SCALE)
                loss = pose_loss(out, target) + rig_weight * rig
                rig_sum += float(rig.detach()) * k
            else:
                out = model(to_input_tensor(images, ROAD_NET_PREPROCESS))
                loss = pose_loss(out, target)
            if training:
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                if scheduler is not None:
                    scheduler.step()
            n += k
            loss_sum += float(loss.detach()) * k
            abs_err += (out[:, :2].detach() - target[:, :2]).abs().sum(0).double().numpy()
    res = {"loss": loss_sum / max(n, 1), "mae_offset_m": abs_err[0] / max(n, 1),
           "mae_heading_rad": abs_err[1] / max(n, 1), "samples": n}
    if training and rig_batches is not None:
        res["rig_loss"] = rig_sum / max(n, 1)
    return res


def _endless(dataset, batch_size: int, seed: int, what: str):
    """Full batches of `dataset`, reshuffled (and re-augmented: dataset.epoch) on every pass, forever.
    A dataset smaller than one batch would make none, and the iterator would spin without end:
    refused here, before the first batch, naming `what` the rows are."""
    if len(dataset) < batch_size:
        raise ValueError(f"{what}: {len(dataset)} rows, fewer than one batch of {batch_size}")

    def batches():
        for rep in itertools.count():
            dataset.epoch = rep
            g = torch.Generator().manual_seed(seed * 1000 + rep)
            yield from DataLoader(dataset, batch_size=batch_size, shuffle=True, generator=g, drop_last=True)
    return batches()


def train_road_net(data: list[str], road_json: list[str], out: str | Path, epochs: int = 4,
                   min_confidence: float = 0.8, rows_every: int = 2, batch_size: int = 128, lr: float = 1e-3,
                   seed: int = 0, val_fraction: float = 0.05, threads: int | None = None,
                   time_limit_min: float | None = None, augment_cfg: PoseAugment | None = None,
                   side_cameras: bool = True, balance_tracks: bool = False, rig_weight: float = 0.0,
                   rig_rows_every: int = 4, rig_batch_rows: int = 32) -> dict:
    """Train RoadNet on the confident road truth of `data` (one road.json per recording) and write
    the checkpoint; returns the per-epoch history. Validation: time blocks of the same recordings
    (models.training.dataset.split_by_time), without augmentation, against the teacher's readings.
    side_cameras=False trains on the centre frames only, so that the side cameras' known offsets
    stay a check the net never saw (benchmarks/road_validation.py). balance_tracks repeats the
    samples of the track with fewer of them (lake or jungle, models.recordings.data) until both
    weigh about the same in an epoch (each repeat gets its own augmentation). rig_weight > 0 adds
    the camera rig's loss (models.evaluation.road_net_rig): every rig_rows_every-th training row
    with all three frames, truth or not (tracks balanced as above when balance_tracks), in batches
    of rig_batch_rows rows beside each training batch."""
    from models.recordings.drivelog import read_recordings
    from models.training.dataset import make_samples, road_truth, split_by_time
    if rig_weight < 0 or rig_rows_every < 1 or rig_batch_rows < 1:
        raise ValueError(f"the rig loss needs rig_weight >= 0, rig_rows_every >= 1 and rig_batch_rows >= 1, "
                         f"got {rig_weight}, {rig_rows_every}, {rig_batch_rows}")
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    recs = read_recordings(data)
    road = road_truth(recs, road_json, min_confidence)
    train_rows, val_rows, all_train_rows = [], [], []
    for r in recs:
        tr, va = split_by_time(r.rows, val_fraction)
        train_rows += tr[::rows_every]
        all_train_rows += tr
        val_rows += va
    kw = dict(road=road, road_unknown="drop", side_cameras=side_cameras)
    train_samples = make_samples(train_rows, **kw)
    if balance_tracks:
        train_samples = balanced_by_track(train_samples, road)
    aug = augment_cfg or PoseAugment()
    train_ds = RoadPoseDataset(train_samples, road, ROAD_NET_PREPROCESS, aug, seed)
    val_ds = RoadPoseDataset(make_samples(val_rows, **kw), road, ROAD_NET_PREPROCESS, None, seed)
    log.info("RoadNet: %d training samples, %d validation samples (confidence >= %.2f)",
             len(train_ds), len(val_ds), min_confidence)
    rig_batches, rig_ds = None, None
    if rig_weight > 0:
        rig_train = all_train_rows[::rig_rows_every]
        if balance_tracks:
            rig_train = balanced_tracks(rig_train)
        rig_ds = RigDataset(rig_train, ROAD_NET_PREPROCESS, aug, seed + 1)
        rig_batches = _endless(rig_ds, rig_batch_rows, seed + 1, "the rig loss's rows with all three camera "
                               "frames (--rig-rows-every, --rig-batch-rows)")
        log.info("camera rig: %d rows, weight %.2f, %d rows per step", len(rig_ds), rig_weight, rig_batch_rows)
    model = RoadNet()
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    steps = epochs * math.ceil(len(train_ds) / batch_size)
    warmup = max(1, steps // 20)     # linear warm-up over 5 % of the steps, then cosine to 0
    sched = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda k: min(1.0, (k + 1) / warmup)
                                              * 0.5 * (1.0 + math.cos(math.pi * min(k, steps) / max(steps, 1))))
    history = []
    for epoch in range(epochs):
        train_ds.epoch = epoch
        g = torch.Generator().manual_seed(seed * 1000 + epoch)
        loader = DataLoader(train_ds, batch_size=batch_size, shuffle=True, generator=g, drop_last=True)
        tr = _epoch(model, loader, optimizer, sched, rig_batches, rig_weight)
        va = _epoch(model, DataLoader(val_ds, batch_size=256)) if len(val_ds) else {}
        history.append({"epoch": epoch + 1, "train": tr, "val": va, "minutes": (time.perf_counter() - t0) / 60})
        log.info("epoch %d: train loss %.4f | val MAE offset %.3f m heading %.4f rad | %.1f min", epoch + 1,
                 tr["loss"], va.get("mae_offset_m", float("nan")), va.get("mae_heading_rad", float("nan")),
                 history[-1]["minutes"])
        if time_limit_min is not None and (time.perf_counter() - t0) / 60 > time_limit_min:
            log.info("time limit reached after epoch %d", epoch + 1)
            break
    prov = {"data": [str(d) for d in data], "road_json": [str(p) for p in road_json],
            "min_confidence": min_confidence, "rows_every": rows_every, "side_cameras": side_cameras,
            "balance_tracks": balance_tracks, "epochs": len(history),
            **({"rig_weight": rig_weight, "rig_rows_every": rig_rows_every, "rig_batch_rows": rig_batch_rows,
                "rig_rows": len(rig_ds)} if rig_ds is not None else {}),
            "batch_size": batch_size, "lr": lr, "seed": seed, "augment": aug.to_dict(),
            "train_samples": len(train_ds), "val_samples": len(val_ds), "history": history}
    save_road_net(model, out, prov)
    return prov


def balanced_by_track(samples, road: dict) -> list:
    """samples (those with road truth), the smaller track's repeated round(larger / smaller) times."""
    return balanced_tracks([s for s in samples if road.get((s.recording, s.row_index)) is not None])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.road_net", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train RoadNet on recordings and their road.json")
    t.add_argument("--data", nargs="+", required=True, metavar="REC")
    t.add_argument("--road-json", nargs="+", required=True, metavar="JSON", help="one per --data, in order")
    t.add_argument("--out", default=str(DEFAULT_ROAD_NET))
    t.add_argument("--epochs", type=int, default=4)
    t.add_argument("--min-confidence", type=float, default=0.8)
    t.add_argument("--rows-every", type=int, default=2)
    t.add_argument("--batch-size", type=int, default=128)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int)
    t.add_argument("--time-limit-min", type=float)
    t.add_argument("--no-side-cameras", action="store_true",
                   help="centre frames only: the side cameras stay an unseen check of the net")
    t.add_argument("--balance-tracks", action="store_true",
                   help="repeat the smaller track's samples so that lake and jungle weigh the same")
    t.add_argument("--rig-weight", type=float, default=0.0,
                   help="weight of the camera rig's loss: on rows with all three frames, truth or not, the "
                        "left/right readings must be the centre's -0.806/+0.825 m, one heading "
                        "(models.evaluation.road_net_rig; 0: off)")
    t.add_argument("--rig-rows-every", type=int, default=4, help="the rig loss's rows: every N-th training row")
    t.add_argument("--rig-batch-rows", type=int, default=32, help="rig rows beside each training batch")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        prov = train_road_net(args.data, args.road_json, args.out, args.epochs, args.min_confidence,
                              args.rows_every, args.batch_size, args.lr, args.seed, threads=args.threads,
                              time_limit_min=args.time_limit_min, side_cameras=not args.no_side_cameras,
                              balance_tracks=args.balance_tracks, rig_weight=args.rig_weight,
                              rig_rows_every=args.rig_rows_every, rig_batch_rows=args.rig_batch_rows)
    except (OSError, ValueError) as e:
        print(f"models.road_net: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: {prov['train_samples']} samples, {prov['epochs']} epochs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
