"""Training throughput: today's default training against `--procs 2`, side by side in one run, with a
per-part profile of a batch (frame read, augmentation, batching, input conversion, forward, backward,
optimizer) and the model step under the levers that were tried.

    python benchmarks/bench_train_step.py [--data data/udacity/lake_a] [--arch laksnet] [--rows-every 4]
        [--repeats 3] [--epochs 3] [--augment recipe|default|none] [--with-single-thread] [--levers]
        [--out benchmarks/results/train_step]

- "1 process" (today's default, what `python -m models.train ...` runs without --procs): one process
  with torch's default threads (one per core, 2 here), batch --batch-size.
- "--procs 2": `python -m models.train ... --procs 2`: two local processes (gloo), 1 torch thread each,
  each taking half of every global batch of --batch-size (epoch_order deals the epoch's permutation
  out round-robin), DDP averaging the gradients: the same global batches, augmentation and optimizer.
- "1 process, 1 thread" (--with-single-thread): the setting of the previous benchmark, for reference.

Every path is a whole real run of models.train's run_training (--epochs epochs, validation and
checkpoint writes included) on the same recordings through the disk frame cache (warmed first); the
rate is the one every epoch's history records (training samples / training seconds, validation not
counted), median over all epochs of --repeats runs per path, the paths alternating run by run, so a
change of the machine's load hits all of them. The run's whole wall time (start-up, validation,
writes) is given beside it, and its last validation MSE: run r of every path has seed --seed + r, so
the paths' final MSEs over the seeds show whether they train alike.

The profile times --profile-batches batches part by part (synchronously), for the one process at its
default threads with --batch-size, and for one --procs 2 process: 1 thread, half the batch (without
the gradient all-reduce). --levers times the model step alone (forward + backward + Adam on one fixed
real batch, median of --step-reps, alternating) under the alternatives tried for a single process:
torch threads, batch size per sample, contiguous against channels-last memory, oneDNN off, and
bfloat16 autocast. Data: data/udacity/lake_a where present, else the test fixtures (a clone).
Writes <out>.json and <out>.md.
"""
from __future__ import annotations

import argparse
import contextlib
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.core.preprocess import to_input_tensor  # noqa: E402
from models.core.registry import create_model, get_preprocess  # noqa: E402
from models.training.augment import AugmentConfig, augment  # noqa: E402
from models.training.cache import default_cache_dir  # noqa: E402
from models.training.distributed import DistContext  # noqa: E402
from models.training.train import (TrainConfig, _batch_to_input, commute_relu_pool, prepare_data,  # noqa: E402
                                   read_state_file, run_training)

PATHS = ("1 process", "--procs 2", "1 process, 1 thread")
PARTS = ("frame read", "augmentation", "batching", "to input", "forward", "backward", "optimizer")
AUGMENTS = {
    # the shipped checkpoints' recipe (docs/models.md): viewpoint synthesis and flips, no photometric
    "recipe": AugmentConfig(contrast=0, saturation=0, blur_prob=0, jpeg_prob=0, shadow_prob=0, brightness=0),
    "default": AugmentConfig(),
    "none": AugmentConfig.none(),
}


def path_config(args, path: str, out: Path, repeat: int = 0) -> TrainConfig:
    """Run `repeat` of a path: seed --seed + repeat (the same seeds for every path)."""
    extra = {"1 process": {}, "--procs 2": {"procs": 2}, "1 process, 1 thread": {"threads": 1}}[path]
    return TrainConfig(data=args.data, arch=args.arch, batch_size=args.batch_size, seed=args.seed + repeat,
                       epochs=args.epochs, rows_every=args.rows_every, val_fraction=0.2,
                       augment=AUGMENTS[args.augment], side_labels="geometric", progress=False, plot=False,
                       cache_dir=args.cache_dir, out=str(out), **extra)


def timed_run(config: TrainConfig) -> dict:
    """One whole training run: its epochs' training rates and its wall time."""
    threads = torch.get_num_threads()
    t0 = time.perf_counter()
    try:
        result = run_training(config)
    finally:
        wall = time.perf_counter() - t0
        torch.set_num_threads(threads)          # run_training sets this process's threads for --threads
    assert result.finished
    history = read_state_file(result.state)["run"]["history"]
    return {"epoch_rates": [h["samples_per_s"] for h in history], "wall_s": wall,
            "train_loss": [h["train_loss"] for h in history], "val_loss": [h["val_loss"] for h in history]}


def profile(model, ds, spec, optimizer, batch_size: int, n_batches: int, seed: int) -> dict:
    """Milliseconds per batch of each part of models.train's step, timed one after the other."""
    t = {k: 0.0 for k in PARTS}
    order = np.random.default_rng(seed).permutation(len(ds))
    loss_fn = nn.MSELoss()
    model.train(True)
    cfg = ds.augment_cfg
    done = 0
    for b in range(n_batches):
        idx = order[(b * batch_size) % len(ds):][:batch_size]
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
        x = _batch_to_input(images, spec, torch.device("cpu"), True)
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


def fast_model(arch: str, seed: int, channels_last: bool = True) -> nn.Module:
    """The model as models.train builds it (max-pool before ReLU, channels-last weights)."""
    torch.manual_seed(seed)
    m = create_model(arch)
    commute_relu_pool(m)
    return m.to(memory_format=torch.channels_last) if channels_last else m


def lever_steps(arch: str, x: torch.Tensor, y: torch.Tensor, reps: int, seed: int, default_threads: int) -> dict:
    """ms per model step (forward + backward + Adam) and per sample under each lever, alternating."""
    n = x.shape[0]
    variants = {  # name: (threads, batch, channels_last, oneDNN on, bf16 autocast)
        f"{default_threads} threads, batch {n} (today)": (default_threads, n, True, True, False),
        f"1 thread, batch {n}": (1, n, True, True, False),
        f"1 thread, batch {n // 2} (one --procs 2 process)": (1, n // 2, True, True, False),
        f"{default_threads} threads, batch {2 * n}": (default_threads, 2 * n, True, True, False),
        f"1 thread, batch {n}, contiguous memory": (1, n, False, True, False),
        f"1 thread, batch {n}, oneDNN off": (1, n, False, False, False),
        f"1 thread, batch {n}, bfloat16 autocast": (1, n, True, True, True),
    }
    xb = torch.cat([x, x])
    models = {k: fast_model(arch, seed, v[2]) for k, v in variants.items()}
    opts = {k: torch.optim.Adam(m.parameters(), lr=1e-4) for k, m in models.items()}
    loss_fn = nn.MSELoss()
    times = {k: [] for k in variants}
    mkldnn_was = torch.backends.mkldnn.enabled
    try:
        for r in range(reps + 2):
            for k, (threads, batch, cl, onednn, bf16) in variants.items():
                torch.set_num_threads(threads)
                torch.backends.mkldnn.enabled = onednn
                xi = (xb if batch > n else x)[:batch]
                xi = xi.contiguous(memory_format=torch.channels_last) if cl else xi.contiguous()
                yi = (torch.cat([y, y]) if batch > n else y)[:batch]
                t0 = time.perf_counter()
                ac = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
                with ac:
                    loss = loss_fn(models[k](xi).float(), yi)
                opts[k].zero_grad(set_to_none=True)
                loss.backward()
                opts[k].step()
                float(loss.detach())
                if r >= 2:                                  # two warm-up steps
                    times[k].append((time.perf_counter() - t0) * 1000)
    finally:
        torch.backends.mkldnn.enabled = mkldnn_was
        torch.set_num_threads(default_threads)
    out = {}
    for k, (threads, batch, *_rest) in variants.items():
        ms = statistics.median(times[k])
        out[k] = {"ms_per_step": round(ms, 2), "samples_per_s": round(batch / ms * 1000, 1), "threads": threads}
    return out


def bench(args) -> dict:
    paths = list(PATHS[:2]) + ([PATHS[2]] if args.with_single_thread else [])
    default_threads = torch.get_num_threads()
    tmp = Path(tempfile.mkdtemp(prefix="bench_train_step_"))
    # warm the frame cache (the first run of a user's decodes once; every later one reads it)
    spec = get_preprocess(args.arch)
    warm = path_config(args, PATHS[0], tmp / "warm.pt")
    data = prepare_data(warm, spec, DistContext(), False)
    runs = {k: [] for k in paths}
    for r in range(args.repeats):
        for k in paths:
            runs[k].append(timed_run(path_config(args, k, tmp / f"{k.replace(' ', '_').strip('-,')}_{r}.pt", r)))
            print(f"repeat {r + 1}, {k}: epochs {runs[k][-1]['epoch_rates']} samples/s, "
                  f"run {runs[k][-1]['wall_s']:.1f} s", flush=True)
    rates = {k: [x for run in runs[k] for x in run["epoch_rates"]] for k in paths}
    med = {k: statistics.median(v) for k, v in rates.items()}
    wall = {k: statistics.median(run["wall_s"] for run in runs[k]) for k in paths}

    ds = data.train_ds
    ds.set_epoch(1)
    torch.set_num_threads(default_threads)
    m = fast_model(args.arch, args.seed)
    prof = {PATHS[0]: profile(m, ds, spec, torch.optim.Adam(m.parameters(), lr=1e-3), args.batch_size,
                              args.profile_batches, 1)}
    torch.set_num_threads(1)
    m = fast_model(args.arch, args.seed)
    prof["one --procs 2 process"] = profile(m, ds, spec, torch.optim.Adam(m.parameters(), lr=1e-3),
                                            args.batch_size // 2, args.profile_batches, 1)
    torch.set_num_threads(default_threads)
    levers = None
    if args.levers:
        items = [ds[i] for i in range(min(args.batch_size, len(ds)))]
        x = to_input_tensor(torch.stack([a for a, _ in items]), spec)
        y = torch.stack([b for _, b in items]).view(-1, 1)
        levers = lever_steps(args.arch, x, y, args.step_reps, args.seed, default_threads)
    return {"arch": args.arch, "input_hw": list(spec.input_hw), "samples": len(ds), "default_threads": default_threads,
            "samples_per_s": {k: {"median": round(med[k], 1), "all": [round(x, 1) for x in rates[k]]} for k in paths},
            "run_wall_s": {k: {"median": round(wall[k], 2), "all": [round(run["wall_s"], 2) for run in runs[k]]}
                           for k in paths},
            "final_val_loss": {k: [run["val_loss"][-1] for run in runs[k]] for k in paths},
            "final_train_loss": {k: [run["train_loss"][-1] for run in runs[k]] for k in paths},
            "ratio_procs2_vs_default": round(med[PATHS[1]] / med[PATHS[0]], 3),
            "ratio_procs2_vs_default_run_wall": round(wall[PATHS[0]] / wall[PATHS[1]], 3),
            "profile_ms_per_batch": prof, "levers": levers, "step_reps": args.step_reps}


def to_markdown(res: dict) -> str:
    a = res["result"]
    r, w = a["samples_per_s"], a["run_wall_s"]
    lines = ["# Training throughput: today's default against --procs 2 (benchmarks/bench_train_step.py)", "",
             f"{res['created_utc']}, {res['machine']}; {a['arch']} ({a['input_hw'][1]}x{a['input_hw'][0]}), "
             f"data {', '.join(res['data'])} (every {res['rows_every']}th row, side cameras: {a['samples']:,} "
             f"training samples), augmentation '{res['augment']}', global batch {res['batch_size']}, "
             f"{res['repeats']} runs of {res['epochs']} epochs per path, alternating; load average at start "
             f"{res['loadavg_start']}, at end {res['loadavg_end']}.", "",
             "| path | samples/s (median of all epochs) | every epoch | whole run, s (median) | final val MSE per run (seed "
             f"{res['seed']}, {res['seed'] + 1}, ...) |",
             "|---|---|---|---|---|"]
    for k in r:
        lines.append(f"| {k} | {r[k]['median']:,.1f} | {', '.join(f'{x:.0f}' for x in r[k]['all'])} "
                     f"| {w[k]['median']:.1f} | {', '.join(f'{x:.5f}' for x in a['final_val_loss'][k])} |")
    lines += ["", f"`--procs 2` / today's default: **{a['ratio_procs2_vs_default']:.2f}x** samples/s in training, "
              f"{a['ratio_procs2_vs_default_run_wall']:.2f}x for the whole run (start-up, validation, writes "
              f"included; {res['epochs']} short epochs, so start-up weighs more than in a real run).", "",
              f"Profile, ms per batch ({res['profile_batches']} batches, parts timed one after the other; "
              f"today: {a['default_threads']} threads, batch {res['batch_size']}; one --procs 2 process: 1 thread, "
              f"batch {res['batch_size'] // 2}, without the gradient all-reduce):", "",
              "| path | " + " | ".join(PARTS) + " | total | ms per sample |", "|---|" + "---|" * (len(PARTS) + 2)]
    for k, p in a["profile_ms_per_batch"].items():
        batch = res["batch_size"] if k == PATHS[0] else res["batch_size"] // 2
        lines.append(f"| {k} | " + " | ".join(f"{p[part]:.1f}" for part in PARTS)
                     + f" | {sum(p.values()):.1f} | {sum(p.values()) / batch:.2f} |")
    if a.get("levers"):
        lines += ["", f"Model step alone (forward + backward + Adam on one fixed real batch, median of "
                  f"{a['step_reps']}, the variants alternating step by step):", "",
                  "| variant | ms per step | samples/s | samples/s per thread |", "|---|---|---|---|"]
        for k, v in a["levers"].items():
            lines.append(f"| {k} | {v['ms_per_step']:.1f} | {v['samples_per_s']:.0f} | "
                         f"{v['samples_per_s'] / v['threads']:.0f} |")
    lines += ["", f"Command: `{res['command']}`", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    lake = ROOT / "data" / "udacity" / "lake_a"
    p.add_argument("--data", nargs="+", default=[str(lake)] if lake.is_dir() else
                   [str(ROOT / "tests" / "fixtures" / n) for n in ("lake_a_40", "jungle_curve_120")])
    p.add_argument("--arch", default="laksnet")
    p.add_argument("--rows-every", type=int, default=None, help="train on every N-th row (default: 4 on lake_a, "
                                                                  "1 on the fixtures)")
    p.add_argument("--repeats", type=int, default=3, help="runs per path")
    p.add_argument("--epochs", type=int, default=3, help="epochs per run")
    p.add_argument("--batch-size", type=int, default=32, help="the global batch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--augment", choices=sorted(AUGMENTS), default="recipe")
    p.add_argument("--cache-dir", default=str(default_cache_dir()), help="the frame cache (models.train's default)")
    p.add_argument("--profile-batches", type=int, default=20)
    p.add_argument("--with-single-thread", action="store_true", help="also one process with 1 torch thread")
    p.add_argument("--levers", action="store_true", help="time the model step under the levers tried")
    p.add_argument("--step-reps", type=int, default=20, help="model-step repetitions per variant (--levers)")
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
           "batch_size": args.batch_size, "repeats": args.repeats, "epochs": args.epochs, "seed": args.seed,
           "profile_batches": args.profile_batches,
           "command": "python benchmarks/bench_train_step.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    res["result"] = bench(args)
    res["loadavg_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    a = res["result"]
    print(f"{a['arch']}: " + ", ".join(f"{k} {v['median']:.0f} samples/s" for k, v in a["samples_per_s"].items())
          + f"; --procs 2 / default {a['ratio_procs2_vs_default']:.2f}x (whole run "
          f"{a['ratio_procs2_vs_default_run_wall']:.2f}x); profile ms/batch {a['profile_ms_per_batch']}", flush=True)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(res, indent=1, allow_nan=False) + "\n")
        out.with_suffix(".md").write_text(to_markdown(res))
        print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
