"""Training throughput: today's training step against the new one, side by side in one run, with a
per-part profile (frame read, augmentation, batching, input conversion, forward, backward, optimizer).

    python benchmarks/bench_train_step.py [--data data/udacity/lake_a] [--arch laksnet] [--rows-every 4]
        [--repeats 3] [--threads 1] [--augment recipe|default|none] [--out benchmarks/results/train_step]

- "old step": the training loop as it was before the resumable rework, kept here as a faithful copy
  (`old_epoch`): a shuffled DataLoader with default collation, the model as built (contiguous
  memory, ReLU before each max-pool), to_input_tensor, MSE, Adam.
- "new step": models.train's own loop (Trainer.train_steps, what `python -m models.train` runs):
  the epoch order from (seed, epoch), the model with max-pool before ReLU (the same numbers) in
  channels-last memory, the learning-rate schedule and the resume bookkeeping (state writes off).
- "new step, 1 loader worker" (--with-worker): the same with `--workers 1`: the frames are read and
  augmented in one DataLoader worker process while the one torch thread computes (1 thread + 1 worker).

Rates are given per wall second and per CPU second (this process and its loader workers): on a
machine shared with other jobs the wall rate swings with their load, the CPU rate much less.

Both train the same dataset object (decoded once, cached in RAM) with the same augmentation from
freshly initialized models of the same seed; per repeat the two alternate, so a change of the
machine's load hits both; medians of --repeats epochs. The profile times --profile-batches batches
of each path part by part (synchronously, so its parts add up to a little more than an epoch's
time per batch). Last, the model step alone: forward, backward and Adam of both models on one fixed
real batch, alternating step by step, which a changing load disturbs least. Data: data/udacity/lake_a where present, else the test fixtures (a clone).
Writes <out>.json and <out>.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.augment import AugmentConfig, augment  # noqa: E402
from models.distributed import DistContext  # noqa: E402
from models.preprocess import to_input_tensor  # noqa: E402
from models.registry import create_model, get_preprocess  # noqa: E402
from models.train import (RunState, StopControl, Trainer, TrainConfig, _batch_to_input, build_model,  # noqa: E402
                          prepare_data)

PATHS = ("old step", "new step", "new step, 1 loader worker")
PARTS = ("frame read", "augmentation", "batching", "to input", "forward", "backward", "optimizer")
AUGMENTS = {
    # the shipped checkpoints' recipe (docs/models.md): viewpoint synthesis and flips, no photometric
    "recipe": AugmentConfig(contrast=0, saturation=0, blur_prob=0, jpeg_prob=0, shadow_prob=0, brightness=0),
    "default": AugmentConfig(),
    "none": AugmentConfig.none(),
}


def old_epoch(model, ds, spec, optimizer, batch_size: int, seed: int, epoch: int) -> int:
    """One epoch of the old training loop (models/train.py before the rework, unchanged)."""
    ds.set_epoch(epoch)
    loader = DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=0,
                        generator=torch.Generator().manual_seed(seed + epoch), drop_last=False)
    loss_fn = nn.MSELoss()
    model.train(True)
    sse, n = 0.0, 0
    for images, target in loader:
        x = to_input_tensor(images, spec).to("cpu", non_blocking=True)
        y = target.to("cpu").view(-1, 1)
        loss = loss_fn(model(x), y)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        sse += float(loss.detach()) * y.shape[0]
        n += y.shape[0]
    return n


def new_epoch(trainer: Trainer, epoch: int) -> int:
    """One epoch of models.train's loop."""
    trainer.run.epoch, trainer.run.batch, trainer.run.sse, trainer.run.n = epoch, 0, 0.0, 0
    with StopControl(trainer.config, time.monotonic(), trainer.ctx, trainer.device) as stop:
        assert trainer.train_steps(stop, Path(tempfile.gettempdir()) / "bench_train_step.state.pt") is None
    return trainer.run.n


def profile(model, ds, spec, optimizer, batch_size: int, n_batches: int, channels_last: bool, seed: int) -> dict:
    """Milliseconds per batch of each part, timed one after the other on the same batches."""
    t = {k: 0.0 for k in PARTS}
    rng_order = np.random.default_rng(seed).permutation(len(ds))
    loss_fn = nn.MSELoss()
    model.train(True)
    cfg = ds.augment_cfg
    done = 0
    for b in range(n_batches):
        idx = rng_order[(b * batch_size) % len(ds):][:batch_size]
        if len(idx) < batch_size:
            break
        imgs, steer = [], []
        for i in idx:
            t0 = time.perf_counter()
            img = ds.images[i]
            t1 = time.perf_counter()
            s = float(ds.steering[i])
            if cfg.enabled:
                rng = np.random.default_rng((ds.seed, ds.epoch, int(i)))
                img, s = augment(img, s, cfg, rng, ds.frame_to_model_x, spec.color_space, spec,
                                 ds.anchors[i] if getattr(ds, "anchors", None) is not None else None)
            t2 = time.perf_counter()
            t["frame read"] += t1 - t0
            t["augmentation"] += t2 - t1
            imgs.append(torch.from_numpy(np.ascontiguousarray(img)))
            steer.append(s)
        t0 = time.perf_counter()
        images, y = torch.stack(imgs), torch.tensor(steer, dtype=torch.float32).view(-1, 1)
        t1 = time.perf_counter()
        x = _batch_to_input(images, spec, torch.device("cpu"), channels_last)
        t2 = time.perf_counter()
        loss = loss_fn(model(x), y)
        t3 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t4 = time.perf_counter()
        optimizer.step()
        float(loss.detach())
        t5 = time.perf_counter()
        for k, a, z in (("batching", t0, t1), ("to input", t1, t2), ("forward", t2, t3), ("backward", t3, t4),
                        ("optimizer", t4, t5)):
            t[k] += z - a
        done += 1
    return {k: round(v / max(done, 1) * 1000, 2) for k, v in t.items()}


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the loader workers, joined at each
    epoch's end): on a machine shared with other jobs, wall time measures the others too."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def model_step_ms(models: dict, x: torch.Tensor, y: torch.Tensor, reps: int) -> dict:
    """Forward + backward + Adam on one fixed real batch, the models alternating step by step
    (a load change hits all alike): median ms per step."""
    loss_fn = nn.MSELoss()
    opts = {k: torch.optim.Adam(m.parameters(), lr=1e-4) for k, (m, _) in models.items()}
    times = {k: [] for k in models}
    for r in range(reps + 2):
        for k, (m, channels_last) in models.items():
            xi = x.contiguous(memory_format=torch.channels_last) if channels_last else x
            t0 = time.perf_counter()
            loss = loss_fn(m(xi), y)
            opts[k].zero_grad(set_to_none=True)
            loss.backward()
            opts[k].step()
            float(loss.detach())
            if r >= 2:                                  # two warm-up steps
                times[k].append((time.perf_counter() - t0) * 1000)
    return {k: round(statistics.median(v), 2) for k, v in times.items()}


def bench(args) -> dict:
    torch.set_num_threads(args.threads)
    aug = AUGMENTS[args.augment]
    cfg = TrainConfig(data=args.data, arch=args.arch, batch_size=args.batch_size, seed=args.seed, epochs=10 ** 6,
                      rows_every=args.rows_every, val_fraction=0.2, augment=aug, threads=args.threads,
                      progress=False, plot=False, state_every_min=1e9, side_labels="geometric")
    ctx, device = DistContext(), torch.device("cpu")
    spec = get_preprocess(args.arch)
    data = prepare_data(cfg, spec, ctx, False)
    ds = data.train_ds

    torch.manual_seed(args.seed)
    old_model = create_model(args.arch)
    old_opt = torch.optim.Adam(old_model.parameters(), lr=cfg.lr)
    torch.manual_seed(args.seed)
    model, net, arch_args = build_model(cfg, device, ctx)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    trainer = Trainer(cfg, ctx, device, spec, data, model, net, opt, arch_args, {}, RunState())
    # the same loop with augmentation in one DataLoader worker process, beside the one compute thread
    torch.manual_seed(args.seed)
    cfg_w = dataclasses.replace(cfg, workers=1)
    model_w, net_w, _ = build_model(cfg_w, device, ctx)
    opt_w = torch.optim.Adam(net_w.parameters(), lr=cfg.lr)
    trainer_w = Trainer(cfg_w, ctx, device, spec, data, model_w, net_w, opt_w, arch_args, {}, RunState())

    paths = PATHS if args.with_worker else PATHS[:2]
    rates = {k: [] for k in paths}
    cpu_rates = {k: [] for k in paths}
    for r in range(args.repeats):
        for k in paths:
            t0, c0 = time.perf_counter(), _cpu_s()
            n = (old_epoch(old_model, ds, spec, old_opt, args.batch_size, args.seed, r + 1) if k == PATHS[0]
                 else new_epoch(trainer if k == PATHS[1] else trainer_w, r + 1))
            rates[k].append(n / (time.perf_counter() - t0))
            cpu_rates[k].append(n / (_cpu_s() - c0))
        print(f"repeat {r + 1}: " + ", ".join(f"{k} {rates[k][-1]:.0f} samples/s ({cpu_rates[k][-1]:.0f} per CPU s)"
                                              for k in paths), flush=True)
    prof = {PATHS[0]: profile(old_model, ds, spec, old_opt, args.batch_size, args.profile_batches, False, 1),
            PATHS[1]: profile(model, ds, spec, opt, args.batch_size, args.profile_batches, True, 1)}
    # (the worker path's parts are the new step's; its data parts overlap the model's)
    ds.set_epoch(1)
    items = [ds[i] for i in range(min(args.batch_size, len(ds)))]
    x = to_input_tensor(torch.stack([a for a, _ in items]), spec)       # what the old loop fed its model
    y = torch.stack([b for _, b in items]).view(-1, 1)
    steps = model_step_ms({PATHS[0]: (old_model, False), PATHS[1]: (model, True)}, x, y, args.step_reps)
    med = {k: statistics.median(v) for k, v in rates.items()}
    cmed = {k: statistics.median(v) for k, v in cpu_rates.items()}
    return {"arch": args.arch, "input_hw": list(spec.input_hw), "samples": len(ds),
            "samples_per_s": {k: {"median": round(med[k], 1), "all": [round(x, 1) for x in rates[k]]} for k in paths},
            "samples_per_cpu_s": {k: {"median": round(cmed[k], 1), "all": [round(x, 1) for x in cpu_rates[k]]}
                                  for k in paths},
            "ratio_new_vs_old": round(med[PATHS[1]] / med[PATHS[0]], 3),
            "ratio_new_vs_old_cpu": round(cmed[PATHS[1]] / cmed[PATHS[0]], 3),
            "ratio_new_worker_vs_old": round(med[PATHS[2]] / med[PATHS[0]], 3) if args.with_worker else None,
            "profile_ms_per_batch": prof,
            "model_step_ms": steps, "model_step_reps": args.step_reps,
            "ratio_model_step_old_vs_new": round(steps[PATHS[0]] / steps[PATHS[1]], 3)}


def to_markdown(res: dict) -> str:
    a = res["result"]
    r, p = a["samples_per_s"], a["profile_ms_per_batch"]
    lines = ["# Training step: old loop vs models.train's loop (benchmarks/bench_train_step.py)", "",
             f"{res['created_utc']}, {res['machine']}; {a['arch']} ({a['input_hw'][1]}x{a['input_hw'][0]}), "
             f"data {', '.join(res['data'])} (every {res['rows_every']}th row, side cameras: {a['samples']:,} "
             f"training samples), augmentation '{res['augment']}', batch {res['batch_size']}, {res['threads']} torch "
             f"thread(s), medians of {res['repeats']} epochs per path, alternating; load average at start "
             f"{res['loadavg_start']}, at end {res['loadavg_end']}.", "",
             "| path | samples/s, wall (median) | all epochs | samples per CPU second (median) | all epochs |",
             "|---|---|---|---|---|"]
    c = a["samples_per_cpu_s"]
    for k in r:
        lines.append(f"| {k} | {r[k]['median']:,.1f} | {', '.join(f'{x:.0f}' for x in r[k]['all'])} "
                     f"| {c[k]['median']:,.1f} | {', '.join(f'{x:.0f}' for x in c[k]['all'])} |")
    worker = (f"; with one loader worker (`--workers 1`) / old, wall: **{a['ratio_new_worker_vs_old']:.2f}x**"
              if a.get("ratio_new_worker_vs_old") is not None else "")
    lines += ["", f"New / old: **{a['ratio_new_vs_old']:.2f}x** wall, **{a['ratio_new_vs_old_cpu']:.2f}x** per CPU "
              f"second{worker}.", "",
              f"Profile, ms per batch of {res['batch_size']} ({res['profile_batches']} batches, parts timed one "
              "after the other):", "",
              "| path | " + " | ".join(PARTS) + " | total |", "|---|" + "---|" * (len(PARTS) + 1)]
    for k in PATHS[:2]:
        lines.append(f"| {k} | " + " | ".join(f"{p[k][part]:.1f}" for part in PARTS)
                     + f" | {sum(p[k].values()):.1f} |")
    st = a["model_step_ms"]
    lines += ["", f"Model step alone (forward + backward + Adam on one fixed real batch, the two models "
              f"alternating step by step, median of {a['model_step_reps']}): old {st[PATHS[0]]:.1f} ms, new "
              f"{st[PATHS[1]]:.1f} ms: **{a['ratio_model_step_old_vs_new']:.2f}x**.",
              "", f"Command: `{res['command']}`", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    lake = ROOT / "data" / "udacity" / "lake_a"
    p.add_argument("--data", nargs="+", default=[str(lake)] if lake.is_dir() else
                   [str(ROOT / "tests" / "fixtures" / n) for n in ("lake_a_40", "jungle_curve_120")])
    p.add_argument("--arch", default="laksnet")
    p.add_argument("--rows-every", type=int, default=None, help="train on every N-th row (default: 4 on lake_a, "
                                                                  "1 on the fixtures)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--augment", choices=sorted(AUGMENTS), default="recipe")
    p.add_argument("--profile-batches", type=int, default=20)
    p.add_argument("--step-reps", type=int, default=30, help="model-step repetitions per model")
    p.add_argument("--with-worker", action="store_true", help="also time the new step with one DataLoader worker")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "train_step"),
                   help="write <out>.json and <out>.md ('' : don't)")
    args = p.parse_args(argv)
    if args.rows_every is None:
        args.rows_every = 4 if [Path(d).resolve() for d in args.data] == [lake.resolve()] else 1
    res = {"created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, Python {platform.python_version()}, "
                      f"torch {torch.__version__}",
           "loadavg_start": " ".join(f"{x:.2f}" for x in os.getloadavg()),
           "data": [Path(d).name for d in args.data], "rows_every": args.rows_every, "augment": args.augment,
           "batch_size": args.batch_size, "threads": args.threads, "repeats": args.repeats,
           "profile_batches": args.profile_batches,
           "command": "python benchmarks/bench_train_step.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    res["result"] = bench(args)
    res["loadavg_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    a = res["result"]
    print(f"{a['arch']}: " + ", ".join(f"{k} {v['median']:.0f} samples/s" for k, v in a["samples_per_s"].items())
          + f"; new/old {a['ratio_new_vs_old']:.2f}x wall, {a['ratio_new_vs_old_cpu']:.2f}x per CPU s; "
          f"profile ms/batch {a['profile_ms_per_batch']}; model step ms {a['model_step_ms']}", flush=True)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(res, indent=1, allow_nan=False) + "\n")
        out.with_suffix(".md").write_text(to_markdown(res))
        print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
