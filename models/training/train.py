"""Train a steering model on simulator recordings.

    python -m models.train --data REC [REC ...] --arch laksnet --epochs 10 --out checkpoints/x.pt
    python -m models.train --resume checkpoints/x.state.pt [--time-budget-min 60]   (go on where it stopped)
    torchrun --nproc_per_node=2 -m models.train --data REC ... (DistributedDataParallel)

or from Python: `train(TrainConfig(data=["rec1", "rec2"], arch="laksnet", out="x.pt")) -> Path`.

MSE loss, Adam, a learning-rate schedule (constant, cosine per epoch, or linear warm-up then cosine
per step). The checkpoint written to --out holds the weights of the epoch with the lowest validation
loss (or the fewest closed-loop interventions with --loop-data; the last epoch when there is no
validation set) and the provenance (the whole TrainConfig plus what the run derived). Beside it:
the loss plot `<stem>_loss.png`, the learning curve `<stem>_curve.jsonl` (models.training.learning_curve)
and the run's state `<stem>.state.pt`.

The run reads top to bottom in `_train`: prepare the data, build the model and optimizer, restore
a saved state if resuming, then per epoch: train steps, validation, the closed loop, bookkeeping.

Long runs in pieces: the state (weights, optimizer, schedule position, the RNG states of torch,
numpy and Python, the epoch and the batch reached in it, the history and the best epoch's weights,
and keys of the data and of the frame decoding) is written atomically every --state-every-min
minutes, at every epoch's end, when --time-budget-min runs out (mid-epoch; the run then exits 0
saying how to resume) and on SIGTERM/SIGINT. The sample order of an epoch and every sample's
augmentation are functions of (seed, epoch, index), so a run resumed from its last state, however
it was stopped (SIGKILL included), repeats and skips no sample and ends with the same weights as
one that never stopped (tests/test_train_resume.py). A resume on other data is refused.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import datetime
import hashlib
import json
import logging
import math
import os
import pickle
import random
import signal
import struct
import sys
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from models.core.environment import run_environment
from models.recordings.data import TRACKS, balanced_tracks, track_of_recording
from models.training.augment import VIEW_AROUND, AugmentConfig
from models.training.cache import default_cache_dir, fsync_dir, spec_key
from models.core.checkpoint import save_checkpoint
from models.core.vehicle import MAX_SPEED_MPH
from models.training.dataset import LABEL_ANCHORS, ROAD_UNKNOWN_POLICIES, SteeringDataset, make_samples, road_truth, smooth_rows, split_by_time
from models.training.distributed import (DistContext, LaunchError, all_gather_objects, all_reduce_sum, barrier,
                                         cleanup, init_distributed, launch_local)
from models.training.learning_curve import curve_path, plot_curve, write_curve
from models.training.pose_head import PoseAuxNet, pose_loss
from models.evaluation.autonomy import autonomy_pct
from models.core.pilot import PilotError
from models.core.pilot import resolve_device as resolve_device_name
from models.core.preprocess import to_input_tensor
from models.recordings.drivelog import read_recordings
from models.core.registry import create_model, get_preprocess

log = logging.getLogger("models.training.train")

DEFAULT_LR = 1e-3   # the paper's 0.1 diverges with Adam: see docs/models.md (lr study)
LR_SCHEDULES = ("constant", "cosine", "warmup-cosine")
STATE_FORMAT = "laksnet-train-state"
STATE_VERSION = 1


@dataclass
class TrainConfig:
    data: list[str]
    arch: str = "laksnet"
    arch_args: dict = field(default_factory=dict)
    weights_path: str | None = None          # local ImageNet weights for a backbone (init only)
    epochs: int = 10
    batch_size: int = 32
    lr: float = DEFAULT_LR
    lr_schedule: str = "constant"            # "cosine": per epoch; "warmup-cosine": per step (LR_SCHEDULES)
    warmup_steps: int = 0                    # warmup-cosine: linear warm-up over this many optimizer steps
    min_lr_ratio: float = 0.0                # warmup-cosine: the last step's lr / lr
    weight_decay: float = 0.0
    grad_clip_norm: float | None = None      # clip the gradient's global L2 norm (None: off)
    out: str = "checkpoints/model.pt"
    seed: int = 0
    val_data: list[str] = field(default_factory=list)
    fold: str | None = None                  # "I/K": k-fold by recording, recordings I, I+K, ... of
                                             # `data` validate (whole recordings: drivers not trained on)
    val_fraction: float = 0.2
    block_rows: int = 100
    guard_rows: int = 5
    device: str = "auto"
    steering_correction: float = 0.2
    side_cameras: bool = True
    keep_zero_fraction: float = 1.0
    balance_tracks: bool = False             # repeat the smaller track's samples so both weigh the same
    label_smooth_window: int = 1             # rows; >1: train on the moving average of the steering
    side_labels: str = "constant"            # "constant": +-steering_correction; "geometric": the
                                             # corrective steering for the side cameras' measured offset
    rows_every: int = 1                      # train on every N-th row (15 Hz neighbours are near-duplicates)
    label_anchor: str = "driver"             # "road": corrective labels toward the road centre (REC/road.json)
    road_json: list[str] = field(default_factory=list)   # one road truth file per --data (default REC/road.json)
    road_unknown: str = "driver"             # frames without road truth: "driver" labels, or "drop"
    road_unknown_track: dict[str, str] = field(default_factory=dict)   # per track ("jungle": "drop"),
                                             # overriding road_unknown for that track's recordings
    road_min_confidence: float = 0.0         # road poses less confident than this count as unknown
    dagger_states: list[str] = field(default_factory=list)   # models.dagger states files: views from where the
                                             # closed loop drove a model, labelled toward the road (DAgger)
    aux_pose_weight: float = 0.0             # >0: a training-only head also predicts each view's road pose
                                             # (models.training.pose_head), its loss weighted by this
    loop_data: list[str] = field(default_factory=list)   # held-out recordings: select the epoch by the
                                             # real-frame closed loop's interventions per minute
    loop_speed_mph: float | None = None      # the loop's speed (the server's 10 mph); None: the recorded speed
    loop_road_json: list[str] = field(default_factory=list)   # road truth per --loop-data (road judges)
    loop_judge: str = "driver_path"          # the judge whose interventions select the epoch
    loop_side_views: bool = False            # the selection loop warps the nearest recorded camera (--side-views)
    loop_heading_limit_rad: float | None = None   # the selection loop's heading limit (--heading-limit-rad);
                                             # None: the loop's own (0.2 rad)
    loop_view_resets: str = "counted"        # the selection loop's --view-resets: "excused" counts no view reset
                                             # where the road is known and the car was nearer it than the driver
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    workers: int = 0
    threads: int | None = None
    procs: int = 1                           # N > 1: N local CPU processes, data-parallel, --batch-size split
                                             # among them (the same global batches); 0: auto (the CPU cores)
    cache: bool = True
    cache_dir: str | None = None             # disk-backed frame cache (models.training.cache); None: in RAM
    fast_step: bool = True                   # channels-last weights and max-pool before ReLU (the same results
                                             # to float rounding, 1.06-1.10x: docs/models.md); False: the old step
    progress: bool = True
    time_limit_min: float | None = None      # stop after the epoch that crosses this wall time
    time_budget_min: float | None = None     # stop mid-epoch at this wall time, write the state, exit 0 (0: none)
    state_every_min: float = 10.0            # write the run's state this often (and at every epoch's end)
    dist_timeout_min: float = 180.0          # --procs/torchrun: how long a process waits for the others in a
                                             # collective; the main process runs each epoch's selection closed loop
                                             # alone (over 5 min, the old limit, on a shared 2-core CPU)
    state_path: str | None = None            # default <out stem>.state.pt
    resume: str | None = None                # a state file to go on from
    plot: bool = True
    keep_epochs: bool = False                # also keep every epoch's weights as <out stem>_epochNN.pt


#: TrainConfig fields a resume may change; every other one must be what the state was written with.
RESUME_MAY_CHANGE = ("epochs", "workers", "threads", "cache", "cache_dir", "device", "progress",
                     "time_limit_min", "time_budget_min", "state_every_min", "state_path", "resume", "plot", "out",
                     "dist_timeout_min", "keep_epochs")

#: Fields the data key checks instead (the same recordings under another path resume).
_CHECKED_BY_DATA_KEY = ("data", "val_data", "road_json", "dagger_states")


def resolve_device(name: str, ctx_local_rank: int = 0) -> torch.device:
    """The training device: the drive server's rule (models.core.pilot.resolve_device: auto | cpu |
    cuda | cuda:N, auto = CUDA when present), plain 'cuda' being this process's local GPU."""
    try:
        name = resolve_device_name(name)
    except PilotError as exc:
        raise ValueError(str(exc)) from None
    return torch.device("cuda", ctx_local_rank) if name == "cuda" else torch.device(name)


def state_path_for(config: TrainConfig) -> Path:
    if config.state_path:
        return Path(config.state_path)
    out = Path(config.out)
    return out.with_name(out.stem + ".state.pt")


def _recording_info(recs) -> list[dict]:
    return [{"path": str(r.root), "rows": len(r.rows), "report": r.report.to_dict()} for r in recs]


# ---------------------------------------------------------------- the step
def commute_relu_pool(model: nn.Module) -> int:
    """Swap every ReLU that feeds a MaxPool2d in a Sequential into pool-then-ReLU; returns how many.

    Max-pooling commutes with ReLU (a monotone function), and each pooling window passes the same
    element's gradient either way, so outputs and gradients are the same numbers, while the ReLU and
    its backward touch a quarter of the elements. Neither module holds weights, so the state_dict
    (and every checkpoint) is unchanged."""
    swapped = 0
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        i = 0
        while i + 1 < len(seq):
            a, b = seq[i], seq[i + 1]
            if type(a) is nn.ReLU and type(b) is nn.MaxPool2d and not b.return_indices:
                seq[i], seq[i + 1] = b, a
                swapped += 1
                i += 2
            else:
                i += 1
    return swapped


def _batch_to_input(images_u8: torch.Tensor, spec, device: torch.device, channels_last: bool = False) -> torch.Tensor:
    x = to_input_tensor(images_u8, spec).to(device, non_blocking=True)
    return x.contiguous(memory_format=torch.channels_last) if channels_last else x


def _run_epoch(model, loader, spec, device, optimizer=None, loss_fn=None, desc="", show=False,
               grad_clip_norm: float | None = None, channels_last: bool = False) -> tuple[float, int, float, float]:
    """One validation pass (with an optimizer: one training pass, without resume points); returns (sum of squared errors, sample count, sum of predictions, sum of squared
    predictions) of this process: the last two give the spread of what the model predicts, on
    validation passes only (0 while training: no extra device sync per training batch)."""
    training = optimizer is not None
    model.train(training)
    sse, n, psum, psq = 0.0, 0, 0.0, 0.0
    bar = tqdm(loader, desc=desc, unit="batch", leave=False, disable=not show)
    with torch.set_grad_enabled(training):
        for images, target in bar:
            x = _batch_to_input(images, spec, device, channels_last)
            y = target.to(device).view(-1, 1)
            pred = model(x)
            loss = loss_fn(pred, y)
            if training:
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if grad_clip_norm:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip_norm)
                optimizer.step()
            batch_n = y.shape[0]
            sse += float(loss.detach()) * batch_n
            n += batch_n
            if not training:                       # the spread is a validation number only
                p = pred.detach().double()
                psum += float(p.sum())
                psq += float((p * p).sum())
            if show:
                bar.set_postfix(loss=f"{sse / max(n, 1):.4f}")
    return sse, n, psum, psq


# Below this standard deviation of its validation predictions a model steers the same for every
# frame: its head has died (ELUs saturated at -1 or ReLUs at 0), which an NVIDIA model trained
# from scratch at lr 1e-3 without gradient clipping did here on the public recordings.
CONSTANT_OUTPUT_STD = 1e-4


def prediction_std(psum: float, psq: float, n: int) -> float:
    if n <= 0:
        return 0.0
    mean = psum / n
    return math.sqrt(max(psq / n - mean * mean, 0.0))


def lr_factor(config: TrainConfig, epoch: int, step: int, steps_per_epoch: int) -> float:
    """The learning rate / config.lr for optimizer step `step` (0-based, over the whole run) in
    `epoch` (1-based): a function of the position only, so a resumed run continues the schedule."""
    if config.lr_schedule == "constant":
        return 1.0
    if config.lr_schedule == "cosine":       # per epoch, torch's CosineAnnealingLR(T_max=epochs)
        return 0.5 * (1.0 + math.cos(math.pi * (epoch - 1) / max(1, config.epochs)))
    if config.lr_schedule == "warmup-cosine":
        if step < config.warmup_steps:
            return (step + 1) / config.warmup_steps
        total = max(1, config.epochs * steps_per_epoch - config.warmup_steps)
        progress = min(1.0, (step - config.warmup_steps) / total)
        return config.min_lr_ratio + (1.0 - config.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
    raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {config.lr_schedule!r}")


def epoch_order(n: int, seed: int, epoch: int, rank: int = 0, world_size: int = 1) -> np.ndarray:
    """The sample indices of one epoch for one process: a permutation drawn from (seed, epoch) only
    (no generator state to carry across a resume). With several processes it is padded to a
    multiple of world_size and dealt out like torch's DistributedSampler."""
    g = torch.Generator().manual_seed((seed % (1 << 31)) * 1_000_003 + epoch)
    perm = torch.randperm(n, generator=g).numpy()
    if world_size > 1:
        per_rank = -(-n // world_size)
        perm = np.concatenate([perm, perm[:per_rank * world_size - n]])[rank::world_size]
    return perm


class _Batches(torch.utils.data.Sampler):
    """Batches of an epoch's order from batch `start` on (a resumed epoch skips what it did)."""

    def __init__(self, order: np.ndarray, batch_size: int, start: int = 0):
        self.order, self.batch_size, self.start = order, batch_size, start

    def __len__(self) -> int:
        return max(0, -(-len(self.order) // self.batch_size) - self.start)

    def __iter__(self):
        for b in range(self.start, -(-len(self.order) // self.batch_size)):
            yield self.order[b * self.batch_size:(b + 1) * self.batch_size].tolist()


# ---------------------------------------------------------------- data
@dataclass
class TrainData:
    recs: list
    val_recs: list
    split: dict
    train_rows: int
    train_ds: SteeringDataset
    val_ds: SteeringDataset | None
    road_truth_samples: int
    val_zero_mse: float | None
    keys: dict                               # data and cache keys, checked on resume


def _data_key(train_ds: SteeringDataset, val_ds: SteeringDataset | None) -> str:
    """A hash of what the run trains and validates on: every sample's recording folder, image file,
    camera and label (float32), so moving the data folder keeps the key and other data changes it."""
    h = hashlib.sha1()
    for ds in (train_ds, val_ds):
        if ds is None:
            continue
        h.update(f"|{len(ds)}|".encode())
        for s, y in zip(ds.samples, ds.steering):
            h.update(f"{s.recording}/{Path(s.path).name}/{s.camera}/{s.anchor}/".encode())
            if s.view is not None:                # a DAgger view (older runs' keys stay as they were)
                h.update(f"view{s.view}/".encode())
            h.update(np.float32(y).tobytes())
    return h.hexdigest()[:20]


def check_labels_config(config: TrainConfig) -> None:
    """Refuse, before any recording is read, label options that contradict one another: those that
    only road-anchored labels use, given without --label-anchor road, would silently do nothing."""
    if config.label_anchor not in LABEL_ANCHORS:
        raise ValueError(f"label_anchor must be one of {LABEL_ANCHORS}, got {config.label_anchor!r}")
    if config.aux_pose_weight > 0 and config.label_anchor != "road":
        raise ValueError("--aux-pose-weight needs --label-anchor road: the pose head learns each view's "
                         "pose relative to the road centre, which only the road truth gives")
    if config.augment.view_around == "road" and config.label_anchor != "road":
        raise ValueError("--view-around road needs --label-anchor road: the views are drawn around the road "
                         "centre, which only the road truth places")
    if (config.road_unknown_track or config.road_unknown != "driver") and config.label_anchor != "road":
        raise ValueError("--road-unknown and --road-unknown-track need --label-anchor road: they say what becomes "
                         "of the frames without road truth, and only road-anchored labels ask that")
    if config.dagger_states and config.label_anchor != "road":
        raise ValueError("--dagger-states needs --label-anchor road: the loop's views are labelled toward the road "
                         "centre, which only the road truth places")
    unknown_tracks = set(config.road_unknown_track) - set(TRACKS)
    if unknown_tracks:
        raise ValueError(f"--road-unknown-track: no track {sorted(unknown_tracks)} (tracks: {', '.join(TRACKS)})")


def prepare_data(config: TrainConfig, spec, ctx: DistContext, show: bool) -> TrainData:
    """Recordings -> split -> labelled samples -> decoded (cached) datasets."""
    check_labels_config(config)
    all_recs = read_recordings(config.data)      # in --data order, as --road-json's files are
    recs = list(all_recs)
    val_recs = read_recordings(config.val_data) if config.val_data else []
    if config.fold:
        fold_i, fold_k = parse_fold(config.fold, len(recs))
        val_recs = [r for j, r in enumerate(recs) if j % fold_k == fold_i]
        recs = [r for j, r in enumerate(recs) if j % fold_k != fold_i]
    train_rows, val_rows = [], []
    # Optional label smoothing is per recording, before the split; validation keeps recorded steering.
    if val_recs:
        for r in recs:
            train_rows += smooth_rows(r.rows, config.label_smooth_window)
        for r in val_recs:
            val_rows += r.rows
        split = {"method": f"k-fold by recording, fold {config.fold}" if config.fold else "val-data",
                 "val_data": _recording_info(val_recs)}
    else:
        for r in recs:
            tr, va = split_by_time(r.rows, config.val_fraction, config.block_rows, config.guard_rows)
            smoothed = {row.row_index: row for row in smooth_rows(r.rows, config.label_smooth_window)}
            train_rows += [smoothed[row.row_index] for row in tr]
            val_rows += va
        split = {"method": "time-blocks", "val_fraction": config.val_fraction,
                 "block_rows": config.block_rows, "guard_rows": config.guard_rows}
    if config.rows_every > 1:
        train_rows = train_rows[::config.rows_every]
    side_offset = side_distance = None
    if config.side_labels == "geometric":
        from models.evaluation.camera import UNITY_CAMERA
        side_offset, side_distance = UNITY_CAMERA.side_offset_m, config.augment.return_distance_m
    elif config.side_labels != "constant":
        raise ValueError(f"side_labels must be 'constant' or 'geometric', got {config.side_labels!r}")
    road = road_truth(all_recs, config.road_json,
                      config.road_min_confidence) if config.label_anchor == "road" else None
    unknown_by_recording = {r.name: config.road_unknown_track[track_of_recording(r.name)]
                            for r in recs if track_of_recording(r.name) in config.road_unknown_track}
    train_samples = make_samples(train_rows, config.steering_correction, config.side_cameras,
                                 config.keep_zero_fraction, config.seed, side_offset_m=side_offset,
                                 return_distance_m=config.augment.return_distance_m if road is not None
                                 else side_distance, road=road, road_unknown=config.road_unknown,
                                 road_unknown_by_recording=unknown_by_recording)
    if config.dagger_states:
        from models.training.dagger import dagger_samples
        added = dagger_samples(config.dagger_states, train_rows, road, config.augment.return_distance_m,
                               config.side_cameras)
        if ctx.is_main:
            log.info("DAgger: %d views from %s", len(added), ", ".join(config.dagger_states))
        train_samples += added
    if config.balance_tracks:
        train_samples = balanced_tracks(train_samples)
    val_samples = make_samples(val_rows, side_cameras=False)
    if not train_samples:
        raise ValueError("no training samples (check --data and --val-fraction)")
    if ctx.is_main:
        side = (f"geometric labels, return within {config.augment.return_distance_m:g} m"
                if config.side_labels == "geometric" else f"correction {config.steering_correction:.3f}")
        log.info("%d training rows -> %d samples (side cameras %s, %s); %d validation frames",
                 len(train_rows), len(train_samples), config.side_cameras, side, len(val_samples))
    train_ds = SteeringDataset(train_samples, spec, config.augment, seed=config.seed, cache=config.cache,
                               progress=show, cache_dir=config.cache_dir, with_pose=config.aux_pose_weight > 0)
    val_ds = SteeringDataset(val_samples, spec, None, cache=config.cache, progress=show,
                             cache_dir=config.cache_dir) if val_samples else None
    val_zero_mse = float(np.mean(val_ds.steering.astype(np.float64) ** 2)) if val_ds is not None else None
    if ctx.is_main and val_zero_mse is not None:
        log.info("validation zero-predictor MSE %.5f (the baseline to beat)", val_zero_mse)
    keys = {"data": _data_key(train_ds, val_ds), "cache": spec_key(spec),
            "train_samples": len(train_ds), "val_frames": len(val_ds) if val_ds is not None else 0}
    return TrainData(recs, val_recs, split, len(train_rows), train_ds, val_ds,
                     sum(s.anchor is not None for s in train_samples), val_zero_mse, keys)


def build_model(config: TrainConfig, device: torch.device,
                ctx: DistContext) -> tuple[nn.Module, nn.Module, dict, PoseAuxNet | None]:
    """(model, what trains it: the model, or the model with its pose head, or either's DDP wrapper,
    arch_args for the checkpoint, the pose head's wrapper with --aux-pose-weight)."""
    arch_args = dict(config.arch_args)
    build_args = dict(arch_args)
    if config.weights_path:
        build_args["weights_path"] = config.weights_path
    model = create_model(config.arch, **build_args)
    if config.fast_step:
        commute_relu_pool(model)
        model = model.to(memory_format=torch.channels_last)
    model = model.to(device)
    pose_net = PoseAuxNet(model).to(device) if config.aux_pose_weight > 0 else None
    net = pose_net if pose_net is not None else model
    if ctx.enabled:
        net = nn.parallel.DistributedDataParallel(
            net, device_ids=[device.index] if device.type == "cuda" else None)
    return model, net, arch_args, pose_net


def make_provenance(config: TrainConfig, data: TrainData, n_params: int, ctx: DistContext,
                    device: torch.device) -> dict:
    """The whole config (dataclasses.asdict) plus what the run derived from it."""
    prov = dataclasses.asdict(config)
    prov.update({
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(["python -m models.train"] + sys.argv[1:]) if sys.argv else "",
        "data": _recording_info(data.recs),        # the folders of config.data, with rows and reader reports
        "split": data.split,
        "train_rows": data.train_rows, "train_samples": len(data.train_ds),
        "val_frames": len(data.val_ds) if data.val_ds is not None else 0, "val_zero_mse": data.val_zero_mse,
        "road_truth_samples": data.road_truth_samples, "keys": data.keys,
        "optimizer": "Adam", "loss": "MSE" + (f" + {config.aux_pose_weight:g} x road pose (training-only head)"
                                              if config.aux_pose_weight > 0 else ""),
        "init_weights": config.weights_path,
        "selected_by": _loop_selection(config) if config.loop_data else
                       ("val MSE" if data.val_ds is not None else "train MSE"),
        "parameters": n_params, "world_size": ctx.world_size, "device": str(device),
        "torch_version": str(torch.__version__),
        # the machine and install of the session that wrote the file (models.core.environment)
        "environment": run_environment(),
    })
    return prov


# ---------------------------------------------------------------- run state (resume)
@dataclass
class RunState:
    """Where a run is: the epoch under way and the batches done in it, and everything an
    uninterrupted run would carry from there."""
    epoch: int = 1
    batch: int = 0                    # batches of `epoch` done
    step: int = 0                     # optimizer steps done, whole run
    sse: float = 0.0                  # this epoch's training sums so far (this process)
    n: int = 0
    epoch_seconds: float = 0.0        # training seconds spent on this epoch so far
    history: list = field(default_factory=list)
    best_score: float = math.inf
    best_val: float = math.inf
    best_epoch: int | None = None
    diverged: bool = False
    stopped_early: bool = False
    finished: bool = False
    sessions: int = 1
    train_seconds: float = 0.0        # over all sessions


def _rng_state() -> dict:
    np_state = np.random.get_state()
    py_state = random.getstate()
    return {"torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "numpy": {"kind": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                      "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
            "python": [py_state[0], list(py_state[1]), py_state[2]]}


def _set_rng_state(rng: dict) -> None:
    torch.set_rng_state(rng["torch"])
    if rng.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    n = rng["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = rng["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))


def write_state_file(path: Path, payload: dict) -> Path:
    """torch.save to a temporary file beside `path`, fsync, os.replace, fsync the folder: a crash
    at any moment leaves the previous state or the new one, never half of one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return path


def read_state_file(path: str | Path) -> dict:
    """A state file's dict (weights_only: data, never code); ValueError with the reason."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--resume {path}: no such state file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError,
            struct.error) as exc:
        raise ValueError(f"--resume {path}: not a readable training state ({str(exc).splitlines()[0]})") from None
    if not isinstance(payload, dict) or payload.get("format") != STATE_FORMAT:
        raise ValueError(f"--resume {path}: not a {STATE_FORMAT} file")
    if payload.get("version") != STATE_VERSION:
        raise ValueError(f"--resume {path}: state version {payload.get('version')}, this program reads {STATE_VERSION}")
    return payload


def _plain_config(config: TrainConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def config_from_dict(d: dict) -> TrainConfig:
    d = dict(d)
    d["augment"] = AugmentConfig(**d.get("augment", {}))
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in d.items() if k in known})


def check_resume(state: dict, config: TrainConfig, keys: dict, ctx: DistContext) -> None:
    """Refuse, with the reason, a resume that would not continue the same run."""
    where = f"--resume {config.resume}"
    defaults = _plain_config(TrainConfig(data=[]))  # a setting newer than the state: its default then
    saved = {**defaults, **state["config"]}
    now = _plain_config(config)
    changed = [k for k in now if k not in RESUME_MAY_CHANGE + _CHECKED_BY_DATA_KEY and saved.get(k) != now[k]]
    if changed:
        detail = "; ".join(f"{k}: {saved.get(k)!r} then, {now[k]!r} now" for k in changed[:4])
        raise ValueError(f"{where}: the state was written by a run with other settings ({detail}); "
                         "resume with the same settings (or just --resume STATE)")
    if config.epochs != saved.get("epochs") and config.lr_schedule != "constant":
        raise ValueError(f"{where}: --epochs {config.epochs} would change the {config.lr_schedule} schedule "
                         f"of a run of {saved.get('epochs')} epochs")
    if state["keys"]["data"] != keys["data"]:
        raise ValueError(f"{where}: the state was written for other data ({state['keys']['train_samples']} "
                         f"training samples, data key {state['keys']['data']}; these recordings give "
                         f"{keys['train_samples']}, key {keys['data']}); resume with the recordings it started on")
    if state["keys"]["cache"] != keys["cache"]:
        raise ValueError(f"{where}: the state's frames were decoded with another preprocessing or decoder "
                         f"(cache key {state['keys']['cache']}, now {keys['cache']}); they would not be the same images")
    if state["world_size"] != ctx.world_size:
        raise ValueError(f"{where}: written by {state['world_size']} process(es), resumed with {ctx.world_size}; "
                         "the sample order per process would differ")


# ---------------------------------------------------------------- stopping and state writes
class StopControl:
    """Decides after every batch whether to write the state and whether to stop: the time budget
    and the state interval (rank 0's clock), SIGTERM/SIGINT (any process). All processes agree
    (one tiny all-reduce per batch under DDP)."""

    def __init__(self, config: TrainConfig, t_start: float, ctx: DistContext, device: torch.device):
        self.config, self.t_start, self.ctx, self.device = config, t_start, ctx, device
        self.last_state = time.monotonic()
        self.signal: int | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(ValueError):          # not the main thread: no handlers
                self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _on_signal(self, signum, _frame) -> None:
        self.signal = signum
        signal.signal(signum, self._previous.get(signum, signal.SIG_DFL))   # a second one acts at once

    def budget_spent(self) -> bool:
        b = self.config.time_budget_min
        return b is not None and b > 0 and time.monotonic() - self.t_start >= b * 60

    def check(self) -> tuple[bool, bool]:
        """(write the state now, stop now: then the caller writes it)."""
        stop = self.signal is not None or self.ctx.launcher_gone()
        save = False
        if self.ctx.is_main:
            save = time.monotonic() - self.last_state >= self.config.state_every_min * 60
            stop = stop or self.budget_spent()
        if self.ctx.enabled:
            save_n, stop_n = all_reduce_sum([float(save), float(stop)], self.ctx, self.device)
            save, stop = save_n > 0, stop_n > 0
        return save, stop

    def stop_reason(self) -> str:
        if self.signal is not None:
            return signal.Signals(self.signal).name
        if self.ctx.launcher_gone():
            return "end of the --procs launcher"
        return f"time budget of {self.config.time_budget_min:g} min"


@dataclass
class Trainer:
    """Everything one run's steps share."""
    config: TrainConfig
    ctx: DistContext
    device: torch.device
    spec: object
    data: TrainData
    model: nn.Module
    net: nn.Module
    optimizer: torch.optim.Optimizer
    arch_args: dict
    provenance: dict
    run: RunState
    best_state: dict | None = None
    loss_fn: nn.Module = field(default_factory=nn.MSELoss)
    pose_net: PoseAuxNet | None = None       # --aux-pose-weight: the model with its training-only pose head

    @property
    def out(self) -> Path:
        return Path(self.config.out)

    @property
    def show(self) -> bool:
        return self.config.progress and self.ctx.is_main

    @property
    def process_batch(self) -> int:
        """This process's batch: --batch-size, or its share with --procs (the same global batch)."""
        return process_batch_size(self.config, self.ctx)

    def steps_per_epoch(self) -> int:
        per_rank = -(-len(self.data.train_ds) // self.ctx.world_size)
        return -(-per_rank // self.process_batch)

    # -------------------------------------------------------- state
    def write_state(self, path: Path) -> None:
        """Every process takes part (each one's torch RNG state and running epoch sums are kept);
        rank 0 writes."""
        rng = _rng_state()
        per_rank = (all_gather_objects((rng["torch"].numpy().tobytes(), self.run.sse, self.run.n), self.ctx)
                    if self.ctx.enabled else None)
        if not self.ctx.is_main:
            return
        run = dataclasses.asdict(self.run)
        if per_rank is not None:
            rng["torch_per_rank"] = [torch.frombuffer(bytearray(b), dtype=torch.uint8) for b, _, _ in per_rank]
            run["sums_per_rank"] = [[sse, n] for _, sse, n in per_rank]
        run["history"] = json.loads(json.dumps(run["history"], default=str))
        payload = {
            "format": STATE_FORMAT, "version": STATE_VERSION,
            "written_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "config": _plain_config(self.config), "keys": self.data.keys, "world_size": self.ctx.world_size,
            "run": run, "model": {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()},
            "optimizer": self.optimizer.state_dict(), "best_state": self.best_state, "rng": rng,
            "pose_head": (None if self.pose_net is None else
                          {k: v.detach().cpu().clone() for k, v in self.pose_net.pose_head.state_dict().items()}),
            # every sample's augmentation draws from numpy default_rng((seed, epoch, index)) and
            # the epoch's order from (seed, epoch): nothing else to keep for them
            "augment_rng": {"kind": "numpy default_rng((seed, epoch, sample index))", "seed": self.config.seed},
        }
        write_state_file(path, payload)

    def restore(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        if self.pose_net is not None:
            self.pose_net.pose_head.load_state_dict(state["pose_head"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.best_state = state["best_state"]
        known = {f.name for f in dataclasses.fields(RunState)}
        self.run = RunState(**{k: v for k, v in state["run"].items() if k in known})
        if self.run.diverged:
            raise ValueError(f"--resume {self.config.resume}: that run diverged at epoch {self.run.epoch - 1} "
                             "(loss not finite); start it anew with a lower --lr or --grad-clip-norm")
        self.run.sessions += 1
        self.run.finished = self.run.epoch > self.config.epochs     # more --epochs extend a finished run
        rng = dict(state["rng"])
        if self.ctx.enabled and rng.get("torch_per_rank"):
            rng["torch"] = rng["torch_per_rank"][self.ctx.rank]
            self.run.sse, self.run.n = state["run"]["sums_per_rank"][self.ctx.rank]
        _set_rng_state(rng)

    # -------------------------------------------------------- steps
    def train_steps(self, stop: StopControl, state_path: Path) -> str | None:
        """The rest of the current epoch's batches; returns why it stopped early, else None."""
        cfg, run = self.config, self.run
        self.data.train_ds.set_epoch(run.epoch)
        order = epoch_order(len(self.data.train_ds), cfg.seed, run.epoch, self.ctx.rank, self.ctx.world_size)
        batches = _Batches(order, self.process_batch, run.batch)
        loader = DataLoader(self.data.train_ds, batch_sampler=batches, num_workers=cfg.workers,
                            generator=torch.Generator().manual_seed(cfg.seed))
        spe = self.steps_per_epoch()
        self.net.train(True)
        bar = tqdm(loader, desc=f"epoch {run.epoch}/{cfg.epochs}", unit="batch", leave=False,
                   disable=not self.show, initial=run.batch, total=spe)
        t0 = time.monotonic()
        for batch in bar:
            x = _batch_to_input(batch[0], self.spec, self.device, cfg.fast_step)
            y = batch[1].to(self.device).view(-1, 1)
            lr = cfg.lr * lr_factor(cfg, run.epoch, run.step, spe)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            if self.pose_net is not None:
                steering, pose = self.net(x)
                loss = self.loss_fn(steering, y)
                total = loss + cfg.aux_pose_weight * pose_loss(pose, batch[2].to(self.device))
            else:
                loss = total = self.loss_fn(self.net(x), y)
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            if cfg.grad_clip_norm:
                torch.nn.utils.clip_grad_norm_(self.net.parameters(), cfg.grad_clip_norm)
            self.optimizer.step()
            run.sse += float(loss.detach()) * y.shape[0]
            run.n += y.shape[0]
            run.batch += 1
            run.step += 1
            if self.show:
                bar.set_postfix(loss=f"{run.sse / max(run.n, 1):.4f}")
            save, stop_now = stop.check()
            if stop_now:                          # the caller writes the state
                run.epoch_seconds += time.monotonic() - t0
                run.train_seconds += time.monotonic() - t0
                bar.close()
                return stop.stop_reason()
            if save:
                now = time.monotonic()
                run.epoch_seconds += now - t0
                run.train_seconds += now - t0
                t0 = now
                self.write_state(state_path)
                stop.last_state = time.monotonic()
        bar.close()
        run.epoch_seconds += time.monotonic() - t0
        run.train_seconds += time.monotonic() - t0
        return None

    def validate(self) -> tuple[float | None, float | None]:
        if self.data.val_ds is None:
            return None, None
        shard = Subset(self.data.val_ds, list(range(self.ctx.rank, len(self.data.val_ds), self.ctx.world_size)))
        loader = DataLoader(shard, batch_size=max(64, self.config.batch_size), shuffle=False,
                            num_workers=self.config.workers, generator=torch.Generator().manual_seed(0))
        vsse, vn, vpsum, vpsq = _run_epoch(self.model, loader, self.spec, self.device, loss_fn=self.loss_fn,
                                           channels_last=self.config.fast_step)
        vsse, vn, vpsum, vpsq = all_reduce_sum([vsse, vn, vpsum, vpsq], self.ctx, self.device)
        val_loss, val_pred_std = vsse / max(vn, 1), prediction_std(vpsum, vpsq, int(vn))
        if self.ctx.is_main and val_pred_std < CONSTANT_OUTPUT_STD:
            log.warning("epoch %d: the model predicts the same steering for every validation frame "
                        "(std %.2g): its head has died; retrain with --grad-clip-norm 1.0 or a lower --lr",
                        self.run.epoch, val_pred_std)
        return val_loss, val_pred_std

    def finish_epoch(self) -> bool:
        """Validation, the closed loop, history, best epoch, checkpoint and curve; False: stop (diverged)."""
        cfg, run = self.config, self.run
        epoch = run.epoch
        sse, n = all_reduce_sum([run.sse, run.n], self.ctx, self.device)
        train_loss = sse / max(n, 1)
        val_loss, val_pred_std = self.validate()
        spe = self.steps_per_epoch()
        run.history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
                            "val_pred_std": val_pred_std, "seconds": round(run.epoch_seconds, 2),
                            "step": run.step,
                            "samples_seen": int(n) + (run.history[-1]["samples_seen"] if run.history else 0),
                            "lr": cfg.lr * lr_factor(cfg, epoch, max(run.step - 1, 0), spe),
                            "samples_per_s": round(int(n) / run.epoch_seconds, 1) if run.epoch_seconds > 0 else None,
                            "val_zero_mse": self.data.val_zero_mse,
                            "wall_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")})
        loop_score = None
        if cfg.loop_data:
            loop_score = _closed_loop_score(self.out, self.model, cfg, self.spec, self.arch_args, self.provenance,
                                            run.history, epoch, self.ctx)
            run.history[-1]["closed_loop"] = loop_score
            if self.ctx.is_main:
                log.info("epoch %d closed loop: %.2f interventions/min, autonomy %.1f %%", epoch,
                         loop_score["interventions_per_min"], loop_score["autonomy_pct"])
        elif cfg.keep_epochs and self.ctx.is_main:       # with --loop-data, the loop's own file is kept
            _save_epoch(self.out, self.model, cfg, self.spec, self.arch_args, self.provenance, run.history, epoch)
        if self.ctx.is_main:
            log.info("epoch %d/%d  train MSE %.5f  val MSE %s  (%.1f s)", epoch, cfg.epochs, train_loss,
                     "-" if val_loss is None else f"{val_loss:.5f}", run.history[-1]["seconds"])
        run.epoch, run.batch, run.sse, run.n, run.epoch_seconds = epoch + 1, 0, 0.0, 0, 0.0
        if not math.isfinite(train_loss) or (val_loss is not None and not math.isfinite(val_loss)):
            run.diverged = True
            if self.ctx.is_main:
                log.error("loss is not finite at epoch %d (lr %g too high?): stopping", epoch, cfg.lr)
            return False
        score = (loop_score["interventions_per_min"] if loop_score is not None
                 else val_loss if val_loss is not None else train_loss)
        if score < run.best_score or (val_loss is None and loop_score is None):
            run.best_score, run.best_epoch = score, epoch
            run.best_val = val_loss if val_loss is not None else train_loss
            self.best_state = {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}
            if self.ctx.is_main:
                self.save_checkpoint()
        if self.ctx.is_main:
            write_curve(curve_path(self.out), run.history)
        return True

    def save_checkpoint(self) -> None:
        run = self.run
        best_val = run.best_val if self.data.val_ds is not None and run.best_epoch is not None else None
        _save(self.out, self.model, self.best_state, self.config, self.spec, self.arch_args, self.provenance,
              run.history, run.best_epoch, None if best_val == math.inf else best_val, run.diverged,
              run.stopped_early)


@dataclass
class TrainResult:
    checkpoint: Path                  # written once an epoch finished (the best so far); may not exist yet
                                      # when a run stopped inside its first epoch
    state: Path
    finished: bool
    stopped: str | None = None        # why a run stopped before its end (resume it), else None


def train(config: TrainConfig) -> Path:
    """Train as configured; return the checkpoint path (written by rank 0)."""
    return run_training(config).checkpoint


def process_batch_size(config: TrainConfig, ctx: DistContext) -> int:
    """Under --procs N each process takes batch_size / N samples of every global batch (epoch_order
    deals the epoch's permutation out round-robin, so global batch b is the single process's batch
    b); under torchrun --batch-size is per process, as it always was."""
    return config.batch_size // ctx.world_size if config.procs > 1 else config.batch_size


def resolve_procs(config: TrainConfig) -> int:
    """The number of training processes: config.procs, or with 0 (auto) the CPU cores this process
    may use (the largest count up to them that divides --batch-size) on the CPU, 1 on a GPU."""
    if config.procs < 0:
        raise ValueError(f"--procs must be >= 0 (0: auto), got {config.procs}")
    if config.procs == 0:
        if resolve_device(config.device).type != "cpu":
            return 1
        return max(n for n in range(1, _cpu_cores() + 1) if config.batch_size % n == 0)
    return config.procs


def _cpu_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_training(config: TrainConfig) -> TrainResult:
    """train() with the outcome: finished, or stopped (time budget, signal) with a state to resume.
    With --procs N > 1 (and not under torchrun) this process launches N training processes
    (models.training.distributed.launch_local) and returns rank 0's outcome."""
    procs = resolve_procs(config)
    if procs != config.procs:
        config = dataclasses.replace(config, procs=procs)
    if procs > 1:
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            raise ValueError("--procs launches its own processes: run either torchrun or --procs N, not both")
        if resolve_device(config.device).type != "cpu":
            raise ValueError(f"--procs {procs} runs CPU processes; on GPUs run torchrun (one process per GPU)")
        if config.batch_size % procs:
            raise ValueError(f"--batch-size {config.batch_size} does not split into --procs {procs} equal shares")
        child = dataclasses.replace(config, threads=config.threads or max(1, _cpu_cores() // procs))
        return launch_local(_run_process, child, procs)
    return _run_process(config)


def _run_process(config: TrainConfig) -> TrainResult:
    """One training process (the only one, a torchrun rank or a --procs rank)."""
    t_start = time.monotonic()
    if config.threads:
        torch.set_num_threads(config.threads)
    # Denormal floats slow CPU math many times over (the suspected cause of an NVIDIA-model epoch
    # that ran 5x slower after a loss spike); flushing them to zero changes no result that matters.
    torch.set_flush_denormal(True)
    ctx: DistContext = init_distributed(resolve_device(config.device).type, timeout_s=config.dist_timeout_min * 60)
    try:
        return _train(config, ctx, t_start)
    finally:
        cleanup(ctx)


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % (1 << 32))
    random.seed(seed)


def _train(config: TrainConfig, ctx: DistContext, t_start: float) -> TrainResult:
    device = resolve_device(config.device, ctx.local_rank)
    _seed_everything(config.seed)
    if config.lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {config.lr_schedule!r}")
    _check_loop_options(config)           # before any data is read: a typo costs no minutes
    state = read_state_file(config.resume) if config.resume else None
    spec = get_preprocess(config.arch)
    state_path = state_path_for(config)

    data = prepare_data(config, spec, ctx, config.progress and ctx.is_main)
    if state is not None:
        check_resume(state, config, data.keys, ctx)
    model, net, arch_args, pose_net = build_model(config, device, ctx)
    if ctx.rank > 0:       # the weights came from rank 0 (DDP); dropout draws its own masks on each rank
        torch.manual_seed(config.seed * 1_000_003 + ctx.rank)
    n_params = sum(p.numel() for p in model.parameters())
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    provenance = make_provenance(config, data, n_params, ctx, device)
    trainer = Trainer(config, ctx, device, spec, data, model, net, optimizer, arch_args, provenance, RunState(),
                      pose_net=pose_net)
    if state is not None:
        trainer.restore(state)
        if ctx.is_main:
            log.info("resumed %s: epoch %d, batch %d of %d (session %d)", config.resume, trainer.run.epoch,
                     trainer.run.batch, trainer.steps_per_epoch(), trainer.run.sessions)
    elif ctx.is_main:
        log.info("arch %s (%d parameters) on %s, world size %d, lr %g (%s), batch %d%s, %d epochs",
                 config.arch, n_params, device, ctx.world_size, config.lr, config.lr_schedule, config.batch_size,
                 f" ({trainer.process_batch} per process, {torch.get_num_threads()} thread(s) each)"
                 if config.procs > 1 else "", config.epochs)

    stopped = None
    with StopControl(config, t_start, ctx, device) as stop:
        while trainer.run.epoch <= config.epochs:
            stopped = trainer.train_steps(stop, state_path)
            if stopped is not None:
                break                                       # mid-epoch: the next session finishes it
            if not trainer.finish_epoch():
                break                                       # diverged
            if config.time_limit_min is not None and time.monotonic() - t_start > config.time_limit_min * 60:
                trainer.run.stopped_early = trainer.run.epoch <= config.epochs
                if ctx.is_main and trainer.run.stopped_early:
                    log.warning("time limit of %.1f min reached after epoch %d: stopping", config.time_limit_min,
                                trainer.run.epoch - 1)
                break
            if trainer.run.epoch <= config.epochs and (stop.signal is not None or stop.budget_spent()):
                stopped = stop.stop_reason()
                break
            trainer.write_state(state_path)                 # every epoch's end is a resume point
            stop.last_state = time.monotonic()
        if stopped is not None:
            trainer.write_state(state_path)
            if ctx.is_main:
                log.warning("stopped by the %s at epoch %d, batch %d of %d; state in %s", stopped,
                            trainer.run.epoch, trainer.run.batch, trainer.steps_per_epoch(), state_path)
                print(f"resume with: python -m models.train --resume {state_path}", flush=True)
            barrier(ctx)
            return TrainResult(trainer.out, state_path, False, stopped)

    trainer.run.finished = True
    if ctx.is_main:
        if trainer.best_state is None:  # diverged in the first epoch: keep what there is, flagged
            trainer.best_state = copy.deepcopy(model.state_dict())
        trainer.save_checkpoint()
        if config.plot:
            plot_curve(trainer.run.history, loss_plot_path(config.out),
                       plot_title(config.arch, config.lr, config.data), data.val_zero_mse)
        best = trainer.run.best_val
        log.info("wrote %s (best epoch %s, val MSE %s) in %.1f s", config.out, trainer.run.best_epoch,
                 "-" if best == math.inf else f"{best:.5f}", time.monotonic() - t_start)
    trainer.write_state(state_path)
    barrier(ctx)
    return TrainResult(trainer.out, state_path, True)


def plot_title(arch: str, lr: float, data: list[str]) -> str:
    """The loss plot's title: the recordings by name when there are a few, else their count."""
    names = ", ".join(Path(d).name for d in data)
    if len(data) > 3 or len(names) > 60:
        names = f"{len(data)} recordings"
    return f"{arch}  lr {lr:g}  data {names}"


def loss_plot_path(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.stem + "_loss.png")


def parse_track_policies(items: list[str]) -> dict[str, str]:
    """["jungle=drop", ...] (--road-unknown-track) -> {"jungle": "drop"}; a malformed item, an
    unknown policy or a track named twice is a ValueError that says which."""
    out: dict[str, str] = {}
    for item in items:
        track, sep, policy = item.partition("=")
        if not sep or not track or policy not in ROAD_UNKNOWN_POLICIES:
            raise ValueError(f"--road-unknown-track {item!r}: expected TRACK=POLICY, POLICY one of "
                             f"{', '.join(ROAD_UNKNOWN_POLICIES)}")
        if track in out:
            raise ValueError(f"--road-unknown-track: track {track!r} given twice")
        out[track] = policy
    return out


def parse_fold(text: str, n_recordings: int) -> tuple[int, int]:
    """'I/K' -> (I, K), checked against the number of recordings."""
    try:
        i, k = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--fold wants I/K (e.g. 0/4), got {text!r}") from None
    if not (k >= 2 and 0 <= i < k):
        raise ValueError(f"--fold {text}: need K >= 2 and 0 <= I < K")
    if n_recordings < k:
        raise ValueError(f"--fold {text}: {n_recordings} recordings cannot make {k} folds")
    return i, k


def _loop_selection(config: TrainConfig) -> str:
    speed = "the recorded speed" if config.loop_speed_mph is None else f"{config.loop_speed_mph:g} mph"
    views = ", views from the nearest camera" if config.loop_side_views else ""
    limit = (f", heading limit {config.loop_heading_limit_rad:g} rad"
             if config.loop_heading_limit_rad is not None else "")
    excused = ", view resets excused where the car was nearer the road" if config.loop_view_resets == "excused" else ""
    return f"closed-loop interventions per minute ({config.loop_judge} judge, {speed}{views}{limit}{excused})"


def _check_loop_options(config: TrainConfig) -> None:
    from models.evaluation.closedloop import JUDGES, MAX_HEADING_LIMIT_RAD, VIEW_RESETS

    if config.loop_judge not in JUDGES:
        raise ValueError(f"--loop-judge {config.loop_judge!r}: one of {', '.join(JUDGES)}")
    if config.loop_road_json and len(config.loop_road_json) != len(config.loop_data):
        raise ValueError(f"--loop-road-json: {len(config.loop_road_json)} files for "
                         f"{len(config.loop_data)} --loop-data recordings (one each, in order)")
    if config.loop_judge != "driver_path" and config.loop_data and not config.loop_road_json:
        raise ValueError(f"--loop-judge {config.loop_judge} needs --loop-road-json (the road truth of each "
                         "--loop-data recording, python -m models.road)")
    if config.loop_speed_mph is not None and not 0 < config.loop_speed_mph <= MAX_SPEED_MPH:
        raise ValueError(f"--loop-speed-mph {config.loop_speed_mph:g}: must be in (0, {MAX_SPEED_MPH:g}]")
    if config.loop_heading_limit_rad is not None and not 0 < config.loop_heading_limit_rad <= MAX_HEADING_LIMIT_RAD:
        raise ValueError(f"--loop-heading-limit-rad {config.loop_heading_limit_rad:g}: must be in "
                         f"(0, {MAX_HEADING_LIMIT_RAD:g}] (the view's made-up border grows with it)")
    if config.loop_view_resets not in VIEW_RESETS:
        raise ValueError(f"--loop-view-resets {config.loop_view_resets!r}: one of {', '.join(VIEW_RESETS)}")


def _closed_loop_score(out, model, config, spec, arch_args, provenance, history, epoch, ctx) -> dict:
    """This epoch's model through the real-frame closed loop on config.loop_data (main process;
    the others wait and receive its result): the selecting judge's interventions per minute (and per km) and autonomy over
    all those recordings, and every judge's interventions per km per recording."""
    result = {}
    if ctx.is_main:
        from models.evaluation.closedloop import HEADING_LIMIT_RAD, LoopConfig, evaluate_closed_loop, rule_count
        from models.evaluation.road import read_json

        path = _save_epoch(out, model, config, spec, arch_args, provenance, history, epoch)
        road = [read_json(p) for p in config.loop_road_json] or None
        judges = tuple(dict.fromkeys(("driver_path", config.loop_judge) + (("road_centre", "road_departure")
                                                                          if road else ())))
        rows = evaluate_closed_loop([path], config.loop_data, baselines=(), threads=config.threads or 1,
                                    config=LoopConfig(speed_mph=config.loop_speed_mph,
                                                      side_views=config.loop_side_views,
                                                      heading_limit_rad=config.loop_heading_limit_rad or HEADING_LIMIT_RAD,
                                                      view_resets=config.loop_view_resets),
                                    road=road, judges=judges)
        if not config.keep_epochs:
            path.unlink()
        elapsed = sum(r["elapsed_s"] for r in rows)
        km = sum(r["distance_km"] for r in rows)
        interventions = sum(r["judges"][config.loop_judge]["interventions"] for r in rows)
        rule = sum(rule_count(r["judges"][config.loop_judge]) for r in rows)
        result = {"judge": config.loop_judge, "speed_mph": config.loop_speed_mph,
                  "interventions": interventions, "elapsed_s": round(elapsed, 2), "km": round(km, 3),
                  "interventions_per_min": interventions / (elapsed / 60.0) if elapsed > 0 else math.inf,
                  "interventions_per_km": interventions / km if km > 0 else math.inf,
                  "autonomy_pct": autonomy_pct(interventions, elapsed) if elapsed > 0 else 0.0,
                  # of those, the judge's own rule where the road was known and the view followed (not the
                  # view running out, not the driver's 1 m rule where the road was unknown): the model's
                  "rule_interventions": rule,
                  "rule_interventions_per_km": rule / km if km > 0 else math.inf,
                  "per_recording": {key: {
                      "interventions": r["judges"][config.loop_judge]["interventions"],
                      "first_intervention_s": r["judges"][config.loop_judge]["first_intervention_s"],
                      "rule_interventions": rule_count(r["judges"][config.loop_judge]),
                      "per_km": {j: v["interventions_per_km"] for j, v in r["judges"].items()}}
                      for key, r in zip(loop_recording_keys(config.loop_data), rows, strict=True)}}
    # every process gets the main one's score: they must agree on the best epoch (and on saving it)
    return all_gather_objects(result, ctx)[0]


def loop_recording_keys(loop_data: list[str]) -> list[str]:
    """The names the selection score files each --loop-data recording under, in order: its folder
    name, or, where two recordings share one (two drivers' `track1`), the path as given."""
    names = [Path(p).name for p in loop_data]
    return names if len(set(names)) == len(names) else [str(p) for p in loop_data]


def epoch_checkpoint_path(out: str | Path, epoch: int) -> Path:
    """Where epoch `epoch`'s own weights go (the selection loop's file; kept with --keep-epochs)."""
    out = Path(out)
    return out.with_name(f"{out.stem}_epoch{epoch:02d}.pt")


def _save_epoch(out, model, config, spec, arch_args, provenance, history, epoch) -> Path:
    """The model as it is at the end of `epoch`, a checkpoint of its own (best_epoch: that epoch)."""
    path = epoch_checkpoint_path(out, epoch)
    _save(path, model, copy.deepcopy(model.state_dict()), config, spec, arch_args, provenance, history,
          epoch, None, False, False)
    return path


def _save(out, model, state, config, spec, arch_args, provenance, history, best_epoch, best_val,
          diverged, stopped_early) -> None:
    prov = dict(provenance)
    prov.update({
        "history": history, "epochs_run": len(history), "best_epoch": best_epoch, "best_val_loss": best_val,
        "final_val_loss": history[-1]["val_loss"] if history else None,
        "final_train_loss": history[-1]["train_loss"] if history else None,
        "diverged": diverged, "stopped_early": stopped_early,
    })
    # Plain JSON types only, so that torch.load(weights_only=True) reads it back (no str subclasses).
    prov = json.loads(json.dumps(prov, default=str))
    current = copy.deepcopy(model.state_dict())
    model.load_state_dict(state)
    try:
        save_checkpoint(out, model, config.arch, arch_args, spec, prov)
    finally:
        model.load_state_dict(current)


# ---------------------------------------------------------------- CLI
def _parse_arch_arg(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--arch-arg wants KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _parse_procs(text: str) -> int:
    if text == "auto":
        return 0
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--procs wants a number or 'auto', got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"--procs must be >= 1 (or 'auto'), got {n}")
    return n


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig(data=[])
    a = AugmentConfig()
    p = argparse.ArgumentParser(prog="python -m models.train", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", nargs="+", default=None,
                   help="recording folders (driving_log.csv + IMG/); required unless --resume")
    p.add_argument("--arch", default=d.arch, help="registered model name (see models.list_models())")
    p.add_argument("--arch-arg", action="append", default=[], type=_parse_arch_arg, metavar="KEY=VALUE",
                   help="architecture argument, e.g. dropout=0.3 (repeatable)")
    p.add_argument("--weights-path", default=None, help="local ImageNet weights for a backbone (never downloaded)")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate (the paper's 0.1 diverges)")
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=d.lr_schedule,
                   help="cosine: per epoch; warmup-cosine: linear warm-up over --warmup-steps, then cosine per step")
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    p.add_argument("--min-lr-ratio", type=float, default=d.min_lr_ratio, help="warmup-cosine: final lr / --lr")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--grad-clip-norm", type=float, default=None, help="clip the gradient L2 norm (off by default)")
    p.add_argument("--out", default=d.out, help="checkpoint path (best epoch); _loss.png, _curve.jsonl and "
                                                ".state.pt go beside it")
    p.add_argument("--seed", type=int, default=d.seed)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--val-data", nargs="+", default=[], help="validation recordings (instead of a split)")
    g.add_argument("--fold", default=None, metavar="I/K",
                   help="k-fold by recording: recordings I, I+K, I+2K, ... of --data validate, whole")
    g.add_argument("--val-fraction", type=float, default=d.val_fraction,
                   help="share of each recording held out, in contiguous time blocks")
    p.add_argument("--block-rows", type=int, default=d.block_rows, help="rows per time block of the split")
    p.add_argument("--guard-rows", type=int, default=d.guard_rows,
                   help="training rows dropped on each side of a validation block")
    p.add_argument("--device", default=d.device, help="auto, cpu, cuda")
    p.add_argument("--side-labels", choices=("constant", "geometric"), default=d.side_labels,
                   help="side-camera labels: +-steering-correction, or the corrective steering for the "
                        "calibrated camera offset and --return-distance-m")
    p.add_argument("--rows-every", type=int, default=d.rows_every, help="train on every N-th row")
    p.add_argument("--label-anchor", choices=LABEL_ANCHORS, default=d.label_anchor,
                   help="corrective labels (views, side cameras) steer back to the driver's path, or to the "
                        "road's centre line where a frame's road pose is known (REC/road.json or --road-json)")
    p.add_argument("--road-json", nargs="+", default=[], metavar="JSON",
                   help="road truth per --data recording, in order (default: REC/road.json)")
    p.add_argument("--road-unknown", choices=ROAD_UNKNOWN_POLICIES, default=d.road_unknown,
                   help="with --label-anchor road: frames without road truth keep driver labels, or are left out")
    p.add_argument("--road-unknown-track", action="append", default=[], metavar="TRACK=POLICY",
                   help="with --label-anchor road: --road-unknown for one track's recordings only "
                        "(e.g. jungle=drop); repeatable")
    p.add_argument("--dagger-states", nargs="+", default=[], metavar="STATES",
                   help="with --label-anchor road: add the views a model saw in the closed loop on the training "
                        "recordings (python -m models.dagger), labelled toward the road centre (DAgger)")
    p.add_argument("--road-min-confidence", type=float, default=d.road_min_confidence,
                   help="with --label-anchor road: road poses below this confidence (0..1) count as unknown")
    p.add_argument("--aux-pose-weight", type=float, default=d.aux_pose_weight,
                   help="with --label-anchor road: a training-only head also predicts each view's offset and "
                        "heading from the road centre, its loss (1 m, 0.1 rad units) weighted by this (0: off)")
    p.add_argument("--loop-data", nargs="+", default=[], metavar="REC",
                   help="held-out recordings: select the epoch by the real-frame closed loop on them")
    p.add_argument("--loop-speed-mph", type=float, default=None,
                   help="drive the selection loop at this speed (the server holds 10); default: the recorded speed")
    p.add_argument("--loop-road-json", nargs="+", default=[], metavar="JSON",
                   help="road truth per --loop-data recording, in order (python -m models.road): the road judges")
    p.add_argument("--loop-judge", default=d.loop_judge,
                   help="the judge whose interventions select the epoch: driver_path, road_centre or road_departure")
    p.add_argument("--loop-side-views", action="store_true",
                   help="the selection loop warps the view from the nearest recorded camera (left, centre, right)")
    p.add_argument("--loop-heading-limit-rad", type=float, default=None,
                   help="the selection loop's heading limit (models.closedloop --heading-limit-rad; default the "
                        "loop's 0.2): 0.3 is measured in docs/closedloop.md, \"The view's heading limit, measured\"")
    p.add_argument("--loop-view-resets", default=d.loop_view_resets, metavar="{counted,excused}",
                   help="the selection loop's view resets (models.closedloop --view-resets): excused counts none "
                        "where the road is known and the car was nearer it than the recorded driver")
    p.add_argument("--view-prob", type=float, default=a.view_prob, help="viewpoint synthesis probability")
    p.add_argument("--view-lateral-m", type=float, default=a.view_lateral_m)
    p.add_argument("--view-yaw-rad", type=float, default=a.view_yaw_rad)
    p.add_argument("--view-around", choices=VIEW_AROUND, default=a.view_around,
                   help="recorded: views within --view-lateral-m / --view-yaw-rad of the recorded pose; road: of the "
                        "road's centre line, where road-anchored labels know the frame's pose")
    p.add_argument("--view-max-lateral-m", type=float, default=a.view_max_lateral_m,
                   help="--view-around road: the largest sideways warp (the closed loop's view limit)")
    p.add_argument("--view-max-yaw-rad", type=float, default=a.view_max_yaw_rad,
                   help="--view-around road: the largest turn of the view (the closed loop's heading limit)")
    p.add_argument("--return-distance-m", type=float, default=a.return_distance_m,
                   help="corrective steering returns the car to the path within this distance")
    p.add_argument("--contrast", type=float, default=a.contrast)
    p.add_argument("--saturation", type=float, default=a.saturation)
    p.add_argument("--blur-prob", type=float, default=a.blur_prob)
    p.add_argument("--jpeg-prob", type=float, default=a.jpeg_prob)
    p.add_argument("--steering-correction", type=float, default=d.steering_correction,
                   help="added to the steering of left-camera images, subtracted for right-camera ones")
    p.add_argument("--no-side-cameras", action="store_true", help="train on the center camera only")
    p.add_argument("--balance-tracks", action="store_true",
                   help="repeat the smaller track's samples (lake or jungle, by recording) round(larger / smaller) "
                        "times, so both tracks weigh about the same in an epoch")
    p.add_argument("--keep-zero-fraction", type=float, default=d.keep_zero_fraction,
                   help="share of zero-steering rows kept for training")
    p.add_argument("--label-smooth-window", type=int, default=d.label_smooth_window,
                   help="train on a centered moving average of the steering over this many rows (odd; 1: off)")
    p.add_argument("--flip-prob", type=float, default=a.flip_prob)
    p.add_argument("--rotation-deg", type=float, default=a.rotation_deg)
    p.add_argument("--shift-px", type=float, default=a.shift_px, help="max horizontal shift, frame pixels")
    p.add_argument("--steering-per-shift-px", type=float, default=a.steering_per_shift_px)
    p.add_argument("--brightness", type=float, default=a.brightness)
    p.add_argument("--shadow-prob", type=float, default=a.shadow_prob)
    p.add_argument("--no-augment", action="store_true", help="turn every augmentation off")
    p.add_argument("--workers", type=int, default=d.workers, help="DataLoader worker processes")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads per process (default: torch's, with --procs the cores / N)")
    p.add_argument("--procs", type=_parse_procs, default=d.procs, metavar="N|auto",
                   help="train in N local CPU processes, data-parallel, each with a share of every batch "
                        "(the same global batches and results up to float rounding; 1.5x on 2 cores: "
                        "docs/models.md); auto: one per CPU core")
    p.add_argument("--no-cache", action="store_true", help="decode JPEGs per sample instead of once")
    p.add_argument("--cache-dir", default=str(default_cache_dir()),
                   help="disk-backed decode-once frame cache (memory-mapped, keyed by preprocessing and image "
                        "hash; the next run decodes nothing); 'memory': keep the decoded frames in RAM instead")
    p.add_argument("--plain-step", action="store_true",
                   help="the old training step (contiguous weights, ReLU before max-pool): the same results to float "
                        "rounding, a little slower (docs/models.md, Training throughput)")
    p.add_argument("--time-limit-min", type=float, default=None, help="stop after the epoch that passes this")
    p.add_argument("--time-budget-min", type=float, default=None,
                   help="stop mid-epoch when this many minutes have passed, write the state, exit 0 (resume later); "
                        "a resumed run keeps its budget per session unless given anew (0: none)")
    p.add_argument("--state-every-min", type=float, default=d.state_every_min,
                   help="write the run's state this often (also at every epoch's end, the budget and SIGTERM/SIGINT)")
    p.add_argument("--state", default=None, metavar="PATH", help="state file (default: <out stem>.state.pt)")
    p.add_argument("--dist-timeout-min", type=float, default=d.dist_timeout_min,
                   help="--procs/torchrun: how long a process waits for the others (the main process runs the "
                        "--loop-data closed loop alone at each epoch's end)")
    p.add_argument("--resume", default=None, metavar="STATE",
                   help="go on from a state file; its settings are used, only --epochs (constant lr), "
                        "--time-budget-min, --time-limit-min, --state-every-min, --threads, --workers, "
                        "--device, --out, --state, --dist-timeout-min, --keep-epochs and cache options may be given anew")
    p.add_argument("--keep-epochs", action="store_true",
                   help="also keep each epoch's own weights as <out stem>_epochNN.pt (--out keeps the best epoch's), "
                        "to probe them later (models.feedback, models.closedloop); may be given on --resume")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--log-level", default="INFO")
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    aug = AugmentConfig.none() if args.no_augment else AugmentConfig(
        flip_prob=args.flip_prob, rotation_deg=args.rotation_deg, shift_px=args.shift_px,
        steering_per_shift_px=args.steering_per_shift_px, brightness=args.brightness,
        shadow_prob=args.shadow_prob, view_prob=args.view_prob, view_lateral_m=args.view_lateral_m,
        view_yaw_rad=args.view_yaw_rad, return_distance_m=args.return_distance_m, contrast=args.contrast,
        saturation=args.saturation, blur_prob=args.blur_prob, jpeg_prob=args.jpeg_prob, view_around=args.view_around,
        view_max_lateral_m=args.view_max_lateral_m, view_max_yaw_rad=args.view_max_yaw_rad)
    return TrainConfig(
        data=args.data or [], arch=args.arch, arch_args=dict(args.arch_arg), weights_path=args.weights_path,
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, lr_schedule=args.lr_schedule,
        warmup_steps=args.warmup_steps, min_lr_ratio=args.min_lr_ratio,
        weight_decay=args.weight_decay, grad_clip_norm=args.grad_clip_norm, out=args.out, seed=args.seed,
        val_data=args.val_data, fold=args.fold,
        val_fraction=0.0 if (args.val_data or args.fold) else args.val_fraction, block_rows=args.block_rows,
        guard_rows=args.guard_rows, device=args.device, steering_correction=args.steering_correction,
        side_cameras=not args.no_side_cameras, keep_zero_fraction=args.keep_zero_fraction, balance_tracks=args.balance_tracks,
        label_smooth_window=args.label_smooth_window, side_labels=args.side_labels, rows_every=args.rows_every,
        label_anchor=args.label_anchor, road_json=args.road_json, road_unknown=args.road_unknown,
        road_unknown_track=parse_track_policies(args.road_unknown_track),
        road_min_confidence=args.road_min_confidence, aux_pose_weight=args.aux_pose_weight,
        dagger_states=args.dagger_states,
        loop_data=args.loop_data, loop_speed_mph=args.loop_speed_mph, loop_road_json=args.loop_road_json,
        loop_judge=args.loop_judge, loop_side_views=args.loop_side_views,
        loop_heading_limit_rad=args.loop_heading_limit_rad, loop_view_resets=args.loop_view_resets, augment=aug,
        workers=args.workers, threads=args.threads, procs=args.procs, cache=not args.no_cache,
        cache_dir=None if args.cache_dir == "memory" else args.cache_dir, fast_step=not args.plain_step,
        progress=not args.no_progress, time_limit_min=args.time_limit_min, time_budget_min=args.time_budget_min,
        state_every_min=args.state_every_min, state_path=args.state, resume=args.resume,
        dist_timeout_min=args.dist_timeout_min, keep_epochs=args.keep_epochs)


def resume_config_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> TrainConfig:
    """--resume STATE: the state's own settings, with the options given on this command line that a
    resume may change; any other option given with another value than the state's is refused."""
    saved = read_state_file(args.resume)["config"]
    given = _plain_config(config_from_args(args))
    default = _plain_config(config_from_args(parser.parse_args([])))
    merged = dict(saved)
    for k, v in given.items():
        if v == default.get(k) and k != "resume":
            continue                                     # not given on this command line
        if k in RESUME_MAY_CHANGE or k in _CHECKED_BY_DATA_KEY:   # the recordings: the data key decides
            merged[k] = v
        elif saved.get(k) != v:
            raise ValueError(f"--resume {args.resume}: --{k.replace('_', '-')} {v!r} differs from the run's "
                             f"{saved.get(k)!r}; a resumed run keeps its settings")
    return config_from_dict(merged)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if args.resume:
            config = resume_config_from_args(args, parser)
        elif not args.data:
            parser.error("--data is required (unless --resume STATE)")
        else:
            config = config_from_args(args)
        result = run_training(config)
    except (ValueError, KeyError) as exc:
        log.error("%s", exc)
        return 2
    except LaunchError as exc:             # a --procs process failed (its own message came first)
        log.error("%s", exc)
        return 1
    if result.finished:
        print(result.checkpoint)
        return 0
    # stopped with its state written: the time budget is a normal end (0), a signal says which
    return 0 if result.stopped is None or result.stopped.startswith("time budget") else \
        128 + int(getattr(signal, result.stopped, signal.SIGTERM))


if __name__ == "__main__":
    sys.exit(main())
