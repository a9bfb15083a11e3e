"""A training run's learning curve: one JSON line per epoch, and its plot.

models.training.train writes `<out stem>_curve.jsonl` beside the checkpoint after every epoch (the whole
file again from the run's history, so a resumed run never holds an epoch twice). Each line: epoch,
optimizer steps and samples so far, the learning rate at the epoch's end, train MSE (augmented, all
cameras), validation MSE and prediction spread (center camera), the validation zero-predictor
MSE, seconds and samples/s of the epoch, and `closed_loop` (the selecting judge's interventions per
minute and per km, autonomy, every judge per km per recording) when the run selects epochs by the
real-frame closed loop (--loop-data; at --loop-speed-mph the plot reads interventions per km).

    python -m models.learning_curve RUN_curve.jsonl [MORE.jsonl ...] --out curve.png [--title T]

The loss plot models.training.train writes beside a checkpoint (`<stem>_loss.png`) is this plot.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def curve_path(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.stem + "_curve.jsonl")


def read_curve(path: str | Path) -> list[dict]:
    """The epochs of one curve file, in order; a clear ValueError for a file that is not one."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ValueError(f"cannot read the learning curve {path}: {exc}") from None
    rows = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{i}: not a JSON line ({exc.msg})") from None
        if not isinstance(row, dict) or "epoch" not in row or "train_loss" not in row:
            raise ValueError(f"{path}:{i}: not a learning-curve line (needs epoch and train_loss)")
        rows.append(row)
    if not rows:
        raise ValueError(f"{path}: no epochs in this learning curve")
    return rows


def write_curve(path: str | Path, history: list[dict]) -> Path:
    """Write the whole curve (atomically: a reader never sees half a file)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(h, default=str, allow_nan=True) + "\n" for h in history))
    tmp.replace(path)
    return path


def plot_curve(history: list[dict], path: str | Path, title: str, val_zero_mse: float | None = None,
               label: str = "") -> Path:
    """Train and validation MSE per epoch, the zero predictor's MSE, and the closed loop's
    interventions per minute on a second axis where the run measured them."""
    return plot_curves([(label, history)], path, title, val_zero_mse)


def plot_curves(runs: list[tuple[str, list[dict]]], path: str | Path, title: str,
                val_zero_mse: float | None = None) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    ax2 = None
    handles, labels = [], []
    for k, (name, history) in enumerate(runs):
        prefix = f"{name}: " if name else ""
        color = f"C{k}" if len(runs) > 1 else None
        epochs = [h["epoch"] for h in history]
        handles += ax.plot(epochs, [h["train_loss"] for h in history], "o-", color=color or "C0",
                           label=prefix + "train MSE (augmented, all cameras)")
        val = [h.get("val_loss") for h in history]
        if any(v is not None for v in val):
            handles += ax.plot(epochs, [np.nan if v is None else v for v in val], "s--", color=color or "C1",
                               label=prefix + "val MSE (center camera)")
        scores = [h.get("closed_loop") or {} for h in history]
        # a loop at a fixed speed (--loop-speed-mph) is read per km, the older one at the recorded speed per minute
        per_km = any(c.get("speed_mph") is not None for c in scores)
        unit = "km" if per_km else "min"
        loop = [c.get(f"interventions_per_{'km' if per_km else 'min'}") for c in scores]
        if any(v is not None for v in loop):      # epochs selected by the real-frame closed loop
            if ax2 is None:
                ax2 = ax.twinx()
                ax2.set_ylabel(f"interventions per {unit}")
            judge = next((c["judge"] for c in scores if c.get("judge")), "driver_path")
            speed = next((f", {c['speed_mph']:g} mph" for c in scores if c.get("speed_mph") is not None), "")
            handles += ax2.plot(epochs, [np.nan if v is None else v for v in loop], "^:", color=color or "tab:red",
                                label=prefix + f"closed loop: interventions / {unit} ({judge}{speed}, held-out)")
        if val_zero_mse is None:
            val_zero_mse = next((h.get("val_zero_mse") for h in history if h.get("val_zero_mse") is not None), None)
    if val_zero_mse is not None:
        handles.append(ax.axhline(val_zero_mse, color="gray", ls="--", label="val MSE of always steering 0"))
    labels = [h.get_label() for h in handles]
    ax.set_xlabel("epoch")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_ylabel("MSE (steering units^2)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    # below the axes, where it hides no curve (several runs make a long legend)
    ax.legend(handles, labels, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=1)
    path = Path(path)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.learning_curve", description=__doc__.split("\n\n")[0])
    p.add_argument("curves", nargs="+", help="<out stem>_curve.jsonl files written by models.training.train")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--title", default="learning curve")
    args = p.parse_args(argv)
    logging.basicConfig(level="INFO", format="%(levelname)s %(name)s: %(message)s")
    try:
        runs = [(Path(c).name.removesuffix("_curve.jsonl") if len(args.curves) > 1 else "", read_curve(c))
                for c in args.curves]
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    print(plot_curves(runs, args.out, args.title))
    return 0


if __name__ == "__main__":
    sys.exit(main())
