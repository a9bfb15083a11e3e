"""Train a steering model on simulator recordings.

    python -m models.train --data REC [REC ...] --arch laksnet --epochs 10 --out checkpoints/x.pt
    torchrun --nproc_per_node=2 -m models.train --data REC ... (DistributedDataParallel)

or from Python: `train(TrainConfig(data=["rec1", "rec2"], arch="laksnet", out="x.pt")) -> Path`.

MSE loss, Adam. The checkpoint written to --out holds the weights of the epoch with the lowest
validation loss (the last epoch when there is no validation set) and the full provenance; a loss
plot `<out stem>_loss.png` is written beside it. Any recording in the simulator's format works
(Unity or the built-in simulator).
"""
from __future__ import annotations

import argparse
import copy
import datetime
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader, DistributedSampler, Subset
from tqdm import tqdm

from models.augment import AugmentConfig
from models.cache import default_cache_dir
from models.checkpoint import save_checkpoint
from models.dataset import LABEL_ANCHORS, SteeringDataset, make_samples, road_truth, smooth_rows, split_by_time
from models.distributed import DistContext, all_reduce_sum, barrier, cleanup, init_distributed
from models.preprocess import to_input_tensor
from models.recordings import read_recordings
from models.registry import create_model, get_preprocess

log = logging.getLogger("models.train")

DEFAULT_LR = 1e-3   # the paper's 0.1 diverges with Adam: see docs/models.md (lr study)


@dataclass
class TrainConfig:
    data: list[str]
    arch: str = "laksnet"
    arch_args: dict = field(default_factory=dict)
    weights_path: str | None = None          # local ImageNet weights for a backbone (init only)
    epochs: int = 10
    batch_size: int = 32
    lr: float = DEFAULT_LR
    lr_schedule: str = "constant"            # or "cosine"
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
    label_smooth_window: int = 1             # rows; >1: train on the moving average of the steering
    side_labels: str = "constant"            # "constant": +-steering_correction; "geometric": the
                                             # corrective steering for the side cameras' measured offset
    rows_every: int = 1                      # train on every N-th row (15 Hz neighbours are near-duplicates)
    label_anchor: str = "driver"             # "road": corrective labels toward the road centre (REC/road.json)
    road_json: list[str] = field(default_factory=list)   # one road truth file per --data (default REC/road.json)
    road_unknown: str = "driver"             # frames without road truth: "driver" labels, or "drop"
    loop_data: list[str] = field(default_factory=list)   # held-out recordings: select the epoch by the
                                             # real-frame closed loop's interventions per minute
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    workers: int = 0
    threads: int | None = None
    cache: bool = True
    cache_dir: str | None = None             # disk-backed frame cache (models.cache); None: in RAM
    progress: bool = True
    time_limit_min: float | None = None      # stop after the epoch that crosses this wall time
    plot: bool = True


def resolve_device(name: str, ctx_local_rank: int = 0) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("--device cuda asked for, but CUDA is not available")
        return torch.device("cuda", ctx_local_rank)
    return torch.device(name)


def _recording_info(recs) -> list[dict]:
    return [{"path": str(r.root), "rows": len(r.rows), "report": r.report.to_dict()} for r in recs]


def _batch_to_input(images_u8: torch.Tensor, spec, device: torch.device) -> torch.Tensor:
    return to_input_tensor(images_u8, spec).to(device, non_blocking=True)


def _run_epoch(model, loader, spec, device, optimizer=None, loss_fn=None, desc="", show=False,
               grad_clip_norm: float | None = None) -> tuple[float, int, float, float]:
    """One pass; returns (sum of squared errors, sample count, sum of predictions, sum of squared
    predictions) of this process: the last two give the spread of what the model predicts, on
    validation passes only (0 while training: no extra device sync per training batch)."""
    training = optimizer is not None
    model.train(training)
    sse, n, psum, psq = 0.0, 0, 0.0, 0.0
    bar = tqdm(loader, desc=desc, unit="batch", leave=False, disable=not show)
    with torch.set_grad_enabled(training):
        for images, target in bar:
            x = _batch_to_input(images, spec, device)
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


def _plot(history: list[dict], path: Path, title: str, val_zero_mse: float | None = None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    epochs = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(epochs, [h["train_loss"] for h in history], "o-", label="train MSE (augmented, all cameras)")
    val = [h["val_loss"] for h in history]
    if any(v is not None for v in val):
        ax.plot(epochs, [np.nan if v is None else v for v in val], "s-", label="val MSE (center camera)")
    if val_zero_mse is not None:
        ax.axhline(val_zero_mse, color="gray", ls="--", label="val MSE of always steering 0")
    ax.set_xlabel("epoch")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_ylabel("MSE (steering units^2)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    loop = [h.get("closed_loop", {}).get("interventions_per_min") for h in history]
    if any(v is not None for v in loop):      # epochs selected by the real-frame closed loop
        ax2 = ax.twinx()
        line, = ax2.plot(epochs, [np.nan if v is None else v for v in loop], "^-", color="tab:red",
                         label="closed loop: interventions / min (held-out)")
        ax2.set_ylabel("interventions per minute")
        handles.append(line)
        labels.append(line.get_label())
    ax.legend(handles, labels, fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_title(arch: str, lr: float, data: list[str]) -> str:
    """The loss plot's title: the recordings by name when there are a few, else their count."""
    names = ", ".join(Path(d).name for d in data)
    if len(data) > 3 or len(names) > 60:
        names = f"{len(data)} recordings"
    return f"{arch}  lr {lr:g}  data {names}"


def loss_plot_path(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.stem + "_loss.png")


def train(config: TrainConfig) -> Path:
    """Train as configured; return the checkpoint path (written by rank 0)."""
    t_start = time.monotonic()
    if config.threads:
        torch.set_num_threads(config.threads)
    # Denormal floats slow CPU math many times over (the suspected cause of an NVIDIA-model epoch
    # that ran 5x slower after a loss spike); flushing them to zero changes no result that matters.
    torch.set_flush_denormal(True)
    requested = config.device if config.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    ctx: DistContext = init_distributed(torch.device(requested).type)
    try:
        return _train(config, ctx, t_start)
    finally:
        cleanup(ctx)


def _train(config: TrainConfig, ctx: DistContext, t_start: float) -> Path:
    device = resolve_device(config.device, ctx.local_rank)
    show = config.progress and ctx.is_main
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    spec = get_preprocess(config.arch)
    out = Path(config.out)

    # ---- data
    recs = read_recordings(config.data)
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
        from models.camera import UNITY_CAMERA
        side_offset, side_distance = UNITY_CAMERA.side_offset_m, config.augment.return_distance_m
    elif config.side_labels != "constant":
        raise ValueError(f"side_labels must be 'constant' or 'geometric', got {config.side_labels!r}")
    if config.label_anchor not in LABEL_ANCHORS:
        raise ValueError(f"label_anchor must be one of {LABEL_ANCHORS}, got {config.label_anchor!r}")
    road = road_truth(read_recordings(config.data), config.road_json) if config.label_anchor == "road" else None
    train_samples = make_samples(train_rows, config.steering_correction, config.side_cameras,
                                 config.keep_zero_fraction, config.seed, side_offset_m=side_offset,
                                 return_distance_m=config.augment.return_distance_m if road is not None
                                 else side_distance, road=road, road_unknown=config.road_unknown)
    val_samples = make_samples(val_rows, side_cameras=False)
    if not train_samples:
        raise ValueError("no training samples (check --data and --val-fraction)")
    if ctx.is_main:
        side = (f"geometric labels, return within {config.augment.return_distance_m:g} m"
                if config.side_labels == "geometric" else f"correction {config.steering_correction:.3f}")
        log.info("%d training rows -> %d samples (side cameras %s, %s); %d validation frames",
                 len(train_rows), len(train_samples), config.side_cameras, side, len(val_samples))
    train_ds = SteeringDataset(train_samples, spec, config.augment, seed=config.seed, cache=config.cache,
                               progress=show, cache_dir=config.cache_dir)
    val_ds = SteeringDataset(val_samples, spec, None, cache=config.cache, progress=show,
                             cache_dir=config.cache_dir) if val_samples else None

    sampler = DistributedSampler(train_ds, num_replicas=ctx.world_size, rank=ctx.rank, shuffle=True,
                                 seed=config.seed) if ctx.enabled else None
    gen = torch.Generator().manual_seed(config.seed)
    train_loader = DataLoader(train_ds, batch_size=config.batch_size, shuffle=sampler is None, sampler=sampler,
                              num_workers=config.workers, generator=gen, drop_last=False)
    val_loader = None
    if val_ds is not None:
        shard = Subset(val_ds, list(range(ctx.rank, len(val_ds), ctx.world_size)))
        val_loader = DataLoader(shard, batch_size=max(64, config.batch_size), shuffle=False,
                                num_workers=config.workers)

    # ---- model
    arch_args = dict(config.arch_args)
    build_args = dict(arch_args)
    if config.weights_path:
        build_args["weights_path"] = config.weights_path
    model = create_model(config.arch, **build_args).to(device)
    n_params = sum(p.numel() for p in model.parameters())
    net = model
    if ctx.enabled:
        net = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = None
    if config.lr_schedule == "cosine":
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, config.epochs))
    elif config.lr_schedule != "constant":
        raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {config.lr_schedule!r}")
    loss_fn = nn.MSELoss()

    val_zero_mse = float(np.mean(val_ds.steering.astype(np.float64) ** 2)) if val_ds is not None else None
    if ctx.is_main and val_zero_mse is not None:
        log.info("validation zero-predictor MSE %.5f (the baseline to beat)", val_zero_mse)
    if ctx.is_main:
        log.info("arch %s (%d parameters) on %s, world size %d, lr %g, batch %d, %d epochs",
                 config.arch, n_params, device, ctx.world_size, config.lr, config.batch_size, config.epochs)

    provenance = {
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(["python -m models.train"] + sys.argv[1:]) if sys.argv else "",
        "data": _recording_info(recs),
        "split": split,
        "train_rows": len(train_rows), "train_samples": len(train_ds),
        "val_frames": len(val_ds) if val_ds is not None else 0, "val_zero_mse": val_zero_mse,
        "epochs": config.epochs, "batch_size": config.batch_size, "seed": config.seed,
        "optimizer": "Adam", "loss": "MSE", "lr": config.lr, "lr_schedule": config.lr_schedule,
        "weight_decay": config.weight_decay, "grad_clip_norm": config.grad_clip_norm,
        "steering_correction": config.steering_correction, "side_cameras": config.side_cameras,
        "keep_zero_fraction": config.keep_zero_fraction, "label_smooth_window_rows": config.label_smooth_window,
        "side_labels": config.side_labels, "rows_every": config.rows_every,
        "label_anchor": config.label_anchor, "road_json": list(config.road_json), "road_unknown": config.road_unknown,
        "road_truth_samples": sum(s.anchor is not None for s in train_samples),
        "loop_data": [str(d) for d in config.loop_data],
        "selected_by": "closed-loop interventions per minute" if config.loop_data else
                       ("val MSE" if val_ds is not None else "train MSE"),
        "augment": config.augment.to_dict(),
        "init_weights": config.weights_path, "parameters": n_params,
        "world_size": ctx.world_size, "device": str(device), "torch_version": str(torch.__version__),
    }

    history: list[dict] = []
    best_score, best_val, best_epoch, best_state = math.inf, math.inf, None, None
    diverged = False
    stopped_early = False
    for epoch in range(1, config.epochs + 1):
        t0 = time.monotonic()
        train_ds.set_epoch(epoch)
        if sampler is not None:
            sampler.set_epoch(epoch)
        sse, n, _, _ = _run_epoch(net, train_loader, spec, device, optimizer, loss_fn,
                                  desc=f"epoch {epoch}/{config.epochs}", show=show,
                                  grad_clip_norm=config.grad_clip_norm)
        sse, n = all_reduce_sum([sse, n], ctx, device)
        train_loss = sse / max(n, 1)
        val_loss = val_pred_std = None
        if val_loader is not None:
            vsse, vn, vpsum, vpsq = _run_epoch(model, val_loader, spec, device, loss_fn=loss_fn)
            vsse, vn, vpsum, vpsq = all_reduce_sum([vsse, vn, vpsum, vpsq], ctx, device)
            val_loss = vsse / max(vn, 1)
            val_pred_std = prediction_std(vpsum, vpsq, int(vn))
            if ctx.is_main and val_pred_std < CONSTANT_OUTPUT_STD:
                log.warning("epoch %d: the model predicts the same steering for every validation frame "
                            "(std %.2g): its head has died; retrain with --grad-clip-norm 1.0 or a lower --lr",
                            epoch, val_pred_std)
        if scheduler is not None:
            scheduler.step()
        history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
                        "val_pred_std": val_pred_std, "seconds": round(time.monotonic() - t0, 2)})
        loop_score = None
        if config.loop_data:
            loop_score = _closed_loop_score(out, model, config, spec, arch_args, provenance, history, epoch, ctx)
            history[-1]["closed_loop"] = loop_score
            if ctx.is_main:
                log.info("epoch %d closed loop: %.2f interventions/min, autonomy %.1f %%", epoch,
                         loop_score["interventions_per_min"], loop_score["autonomy_pct"])
        if ctx.is_main:
            log.info("epoch %d/%d  train MSE %.5f  val MSE %s  (%.1f s)", epoch, config.epochs, train_loss,
                     "-" if val_loss is None else f"{val_loss:.5f}", history[-1]["seconds"])
        if not math.isfinite(train_loss) or (val_loss is not None and not math.isfinite(val_loss)):
            diverged = True
            if ctx.is_main:
                log.error("loss is not finite at epoch %d (lr %g too high?): stopping", epoch, config.lr)
            break
        score = (loop_score["interventions_per_min"] if loop_score is not None
                 else val_loss if val_loss is not None else train_loss)
        if score < best_score or (val_loss is None and loop_score is None):
            best_score, best_epoch = score, epoch
            best_val = val_loss if val_loss is not None else train_loss
            best_state = copy.deepcopy(model.state_dict())
            if ctx.is_main:
                _save(out, model, best_state, config, spec, arch_args, provenance, history, best_epoch,
                      best_val if val_loss is not None else None, diverged, stopped_early)
        if config.time_limit_min is not None and time.monotonic() - t_start > config.time_limit_min * 60:
            stopped_early = epoch < config.epochs
            if ctx.is_main and stopped_early:
                log.warning("time limit of %.1f min reached after epoch %d: stopping", config.time_limit_min, epoch)
            break

    if ctx.is_main:
        if best_state is None:  # diverged in the first epoch: keep what there is, flagged
            best_state = copy.deepcopy(model.state_dict())
        _save(out, model, best_state, config, spec, arch_args, provenance, history, best_epoch,
              best_val if val_loader is not None and best_epoch is not None else None, diverged, stopped_early)
        if config.plot:
            _plot(history, loss_plot_path(out), plot_title(config.arch, config.lr, config.data), val_zero_mse)
        log.info("wrote %s (best epoch %s, val MSE %s) in %.1f s", out, best_epoch,
                 "-" if best_val == math.inf else f"{best_val:.5f}", time.monotonic() - t_start)
    barrier(ctx)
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


def _closed_loop_score(out, model, config, spec, arch_args, provenance, history, epoch, ctx) -> dict:
    """This epoch's model through the real-frame closed loop on config.loop_data (main process;
    the others wait): interventions per minute and autonomy over all those recordings."""
    result = {}
    if ctx.is_main:
        from models.closedloop import evaluate_closed_loop

        path = out.with_name(f"{out.stem}_epoch{epoch:02d}.pt")
        _save(path, model, copy.deepcopy(model.state_dict()), config, spec, arch_args, provenance, history,
              epoch, None, False, False)
        rows = evaluate_closed_loop([path], config.loop_data, baselines=(), threads=config.threads or 1)
        path.unlink()
        elapsed = sum(r["elapsed_s"] for r in rows)
        interventions = sum(r["interventions"] for r in rows)
        result = {"interventions": interventions, "elapsed_s": round(elapsed, 2),
                  "interventions_per_min": interventions / (elapsed / 60.0) if elapsed > 0 else math.inf,
                  "autonomy_pct": max(0.0, (1 - interventions * 6.0 / elapsed) * 100) if elapsed > 0 else 0.0,
                  "per_recording": {r["recording"]: {"interventions": r["interventions"],
                                                     "first_intervention_s": r["first_intervention_s"]}
                                    for r in rows}}
    barrier(ctx)
    return result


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


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig(data=[])
    a = AugmentConfig()
    p = argparse.ArgumentParser(prog="python -m models.train", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", nargs="+", required=True, help="recording folders (driving_log.csv + IMG/)")
    p.add_argument("--arch", default=d.arch, help="registered model name (see models.list_models())")
    p.add_argument("--arch-arg", action="append", default=[], type=_parse_arch_arg, metavar="KEY=VALUE",
                   help="architecture argument, e.g. dropout=0.3 (repeatable)")
    p.add_argument("--weights-path", default=None, help="local ImageNet weights for a backbone (never downloaded)")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate (the paper's 0.1 diverges)")
    p.add_argument("--lr-schedule", choices=("constant", "cosine"), default=d.lr_schedule)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--grad-clip-norm", type=float, default=None, help="clip the gradient L2 norm (off by default)")
    p.add_argument("--out", default=d.out, help="checkpoint path (best epoch); a _loss.png goes beside it")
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
    p.add_argument("--road-unknown", choices=("driver", "drop"), default=d.road_unknown,
                   help="with --label-anchor road: frames without road truth keep driver labels, or are left out")
    p.add_argument("--loop-data", nargs="+", default=[], metavar="REC",
                   help="held-out recordings: select the epoch by the real-frame closed loop on them")
    p.add_argument("--view-prob", type=float, default=a.view_prob, help="viewpoint synthesis probability")
    p.add_argument("--view-lateral-m", type=float, default=a.view_lateral_m)
    p.add_argument("--view-yaw-rad", type=float, default=a.view_yaw_rad)
    p.add_argument("--return-distance-m", type=float, default=a.return_distance_m,
                   help="corrective steering returns the car to the path within this distance")
    p.add_argument("--contrast", type=float, default=a.contrast)
    p.add_argument("--saturation", type=float, default=a.saturation)
    p.add_argument("--blur-prob", type=float, default=a.blur_prob)
    p.add_argument("--jpeg-prob", type=float, default=a.jpeg_prob)
    p.add_argument("--steering-correction", type=float, default=d.steering_correction,
                   help="added to the steering of left-camera images, subtracted for right-camera ones")
    p.add_argument("--no-side-cameras", action="store_true", help="train on the center camera only")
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
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads per process")
    p.add_argument("--no-cache", action="store_true", help="decode JPEGs per sample instead of once")
    p.add_argument("--cache-dir", default=str(default_cache_dir()),
                   help="disk-backed decode-once frame cache (memory-mapped, keyed by preprocessing and image "
                        "hash; the next run decodes nothing); 'memory': keep the decoded frames in RAM instead")
    p.add_argument("--time-limit-min", type=float, default=None, help="stop after the epoch that passes this")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--log-level", default="INFO")
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    aug = AugmentConfig.none() if args.no_augment else AugmentConfig(
        flip_prob=args.flip_prob, rotation_deg=args.rotation_deg, shift_px=args.shift_px,
        steering_per_shift_px=args.steering_per_shift_px, brightness=args.brightness,
        shadow_prob=args.shadow_prob, view_prob=args.view_prob, view_lateral_m=args.view_lateral_m,
        view_yaw_rad=args.view_yaw_rad, return_distance_m=args.return_distance_m, contrast=args.contrast,
        saturation=args.saturation, blur_prob=args.blur_prob, jpeg_prob=args.jpeg_prob)
    return TrainConfig(
        data=args.data, arch=args.arch, arch_args=dict(args.arch_arg), weights_path=args.weights_path,
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, lr_schedule=args.lr_schedule,
        weight_decay=args.weight_decay, grad_clip_norm=args.grad_clip_norm, out=args.out, seed=args.seed, val_data=args.val_data,
        fold=args.fold, val_fraction=0.0 if (args.val_data or args.fold) else args.val_fraction, block_rows=args.block_rows,
        guard_rows=args.guard_rows, device=args.device, steering_correction=args.steering_correction,
        side_cameras=not args.no_side_cameras, keep_zero_fraction=args.keep_zero_fraction,
        label_smooth_window=args.label_smooth_window, side_labels=args.side_labels, rows_every=args.rows_every,
        label_anchor=args.label_anchor, road_json=args.road_json, road_unknown=args.road_unknown,
        loop_data=args.loop_data, augment=aug,
        workers=args.workers, threads=args.threads, cache=not args.no_cache,
        cache_dir=None if args.cache_dir == "memory" else args.cache_dir,
        progress=not args.no_progress, time_limit_min=args.time_limit_min)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        path = train(config_from_args(args))
    except (ValueError, KeyError) as exc:
        log.error("%s", exc)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
