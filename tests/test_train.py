"""Training end to end on real frames: the loss falls, checkpoints round-trip, DDP with 2 processes."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from models.training.augment import AugmentConfig
from models.core.checkpoint import load_checkpoint, save_checkpoint
from models.training.dataset import load_model_image
from models.core.preprocess import to_input_tensor
from models.core.registry import create_model, get_preprocess
from models.training.train import TrainConfig, loss_plot_path, main, train

FIX = Path(__file__).parent / "fixtures"
ROOT = Path(__file__).resolve().parents[1]


def test_tiny_training_run_loss_falls_and_checkpoint_has_provenance(tmp_path):
    torch.set_num_threads(1)
    out = tmp_path / "tiny.pt"
    cfg = TrainConfig(data=[str(FIX / "lake_a_40"), str(FIX / "jungle_a_20")], arch="laksnet",
                      arch_args={"dropout": 0.0}, epochs=14, batch_size=16, lr=1e-3, out=str(out), seed=0,
                      val_fraction=0.25, block_rows=5, guard_rows=1, steering_correction=0.3,
                      augment=AugmentConfig.none(), progress=False)
    assert train(cfg) == out
    ck = load_checkpoint(out)
    p = ck.provenance
    hist = [h["train_loss"] for h in p["history"]]
    print("train MSE per epoch", hist)
    assert len(hist) == 14 and hist[-1] < 0.5 * hist[0], hist
    assert p["best_val_loss"] == min(h["val_loss"] for h in p["history"])
    assert p["final_val_loss"] == p["history"][-1]["val_loss"]
    assert p["best_epoch"] == 1 + [h["val_loss"] for h in p["history"]].index(p["best_val_loss"])
    assert [(Path(d["path"]).name, d["rows"]) for d in p["data"]] == [("lake_a_40", 40), ("jungle_a_20", 20)]
    assert (p["epochs"], p["seed"], p["lr"], p["steering_correction"]) == (14, 0, 1e-3, 0.3)
    assert p["augment"]["flip_prob"] == 0.0 and p["split"]["method"] == "time-blocks"
    assert p["val_zero_mse"] > 0 and p["train_samples"] == 3 * p["train_rows"]
    assert ck.arch == "laksnet" and ck.arch_args == {"dropout": 0.0}
    assert ck.preprocess == get_preprocess("laksnet")
    # what a rerun that differs is compared by first: the CPU, torch's kernel level, the libraries
    env = p["environment"]
    assert env["cpu_capability"] == torch.backends.cpu.get_cpu_capability() and env["cpu_model"]
    assert env["packages"]["torch"] == torch.__version__.split("+")[0]
    assert env["packages"]["numpy"] == np.__version__ and env["packages"]["opencv-python-headless"]
    png = loss_plot_path(out)
    assert png.name == "tiny_loss.png" and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_checkpoint_round_trip_keeps_weights_and_preprocessing(tmp_path):
    torch.manual_seed(0)
    model = create_model("nvidia").eval()
    spec = get_preprocess("nvidia")
    path = save_checkpoint(tmp_path / "n.pt", model, "nvidia", {"dropout": 0.5}, spec,
                           {"data": [{"path": "x", "rows": 1}], "epochs": 1})
    raw = torch.load(path, weights_only=True)                 # plain data, no code
    assert raw["preprocess"]["crop_top"] == 65 and raw["arch"] == "nvidia"
    ck = load_checkpoint(path)
    frame = FIX / "jungle_a_20" / "IMG" / "center_2024_01_31_22_09_29_198.jpg"
    x = to_input_tensor(load_model_image(frame, ck.preprocess), ck.preprocess)
    with torch.no_grad():
        assert torch.equal(ck.model(x), model(x))
    assert ck.preprocess == spec and not ck.model.training


def test_cli_validates_on_other_recordings_and_reports_bad_data(tmp_path, caplog):
    torch.set_num_threads(1)
    out = tmp_path / "cli.pt"
    rc = main(["--data", str(FIX / "jungle_a_20"), "--val-data", str(FIX / "lake_w_10"), "--epochs", "1",
               "--out", str(out), "--no-progress", "--threads", "1", "--arch", "nvidia", "--no-side-cameras"])
    assert rc == 0 and out.is_file() and loss_plot_path(out).is_file()
    p = load_checkpoint(out).provenance
    assert p["split"]["method"] == "val-data" and p["val_frames"] == 10 and p["train_samples"] == 20
    assert p["side_cameras"] is False
    assert main(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "x.pt")]) == 2
    assert "recording not found" in caplog.text


def test_torchrun_two_cpu_processes(tmp_path):
    out = tmp_path / "ddp.pt"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "models.train",
           "--data", str(FIX / "lake_a_40"), "--epochs", "2", "--out", str(out), "--val-fraction", "0.25",
           "--block-rows", "5", "--guard-rows", "1", "--threads", "1", "--no-progress", "--device", "cpu"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "DDP rank 1/2" in proc.stderr and "backend gloo" in proc.stderr
    p = load_checkpoint(out).provenance
    assert p["world_size"] == 2 and p["epochs_run"] == 2
    assert np.isfinite(p["best_val_loss"]) and p["val_frames"] == 10


def _one_nvidia_epoch(out: Path, caplog) -> None:
    torch.set_num_threads(1)
    cfg = TrainConfig(data=[str(FIX / "lake_a_40")], arch="nvidia", epochs=1, batch_size=16, out=str(out),
                      val_fraction=0.25, block_rows=5, guard_rows=1, augment=AugmentConfig.none(), progress=False,
                      plot=False)
    with caplog.at_level("WARNING", logger="models.training.train"):
        train(cfg)


def test_a_model_that_predicts_one_constant_is_reported(tmp_path, monkeypatch, caplog):
    """The NVIDIA model trained from scratch at lr 1e-3 without clipping came out of its first
    epoch on the public recordings steering the same for every frame (its head's ELUs stuck at
    -1). Training must say so instead of shipping it silently."""
    import models.training.train as train_module

    def dead_head_nvidia(name, **arch_args):
        model = create_model(name, **arch_args)
        with torch.no_grad():
            model.head[1].bias.fill_(-1e4)            # every unit of the first dense layer at ELU's floor
        return model

    monkeypatch.setattr(train_module, "create_model", dead_head_nvidia)
    _one_nvidia_epoch(tmp_path / "d.pt", caplog)
    std = load_checkpoint(tmp_path / "d.pt").provenance["history"][0]["val_pred_std"]
    assert std < train_module.CONSTANT_OUTPUT_STD
    assert "predicts the same steering for every validation frame" in caplog.text
    assert "--grad-clip-norm" in caplog.text


def test_a_healthy_model_spreads_its_predictions(tmp_path, caplog):
    import models.training.train as train_module
    _one_nvidia_epoch(tmp_path / "h.pt", caplog)
    assert load_checkpoint(tmp_path / "h.pt").provenance["history"][0]["val_pred_std"] > train_module.CONSTANT_OUTPUT_STD
    assert "predicts the same steering" not in caplog.text


def test_balance_tracks_repeats_the_smaller_track_s_samples(tmp_path):
    """--balance-tracks: the jungle's samples (jungle_a_20, half as many rows as lake_a_40) come
    twice in an epoch, the lake's once; the checkpoint says so."""
    from collections import Counter
    torch.set_num_threads(1)
    runs = {}
    for balance in (False, True):
        out = tmp_path / f"b{int(balance)}.pt"
        cfg = TrainConfig(data=[str(FIX / "lake_a_40"), str(FIX / "jungle_a_20")], arch="laksnet", epochs=1,
                          batch_size=16, out=str(out), val_fraction=0.25, block_rows=5, guard_rows=1,
                          augment=AugmentConfig.none(), progress=False, balance_tracks=balance)
        train(cfg)
        runs[balance] = load_checkpoint(out).provenance
    plain, balanced = runs[False], runs[True]
    assert balanced["balance_tracks"] is True and plain["balance_tracks"] is False
    from models.recordings.data import balanced_tracks
    from models.training.dataset import Sample
    samples = [Sample(Path(f"{rec}/{i}.jpg"), 0.0, "center", rec, i) for rec, n in (("lake_a_40", 30), ("jungle_a_20", 15))
               for i in range(n)]
    counts = Counter(s.recording for s in balanced_tracks(samples))
    assert counts == {"lake_a_40": 30, "jungle_a_20": 30}
    # the training runs: each training row gives 3 samples (side cameras); the jungle's come round(L / J) times
    from models.recordings.drivelog import read_recording
    from models.training.dataset import split_by_time
    lake, jungle = (len(split_by_time(read_recording(FIX / name).rows, 0.25, 5, 1)[0]) for name in ("lake_a_40", "jungle_a_20"))
    assert plain["train_samples"] == 3 * (lake + jungle)
    assert balanced["train_samples"] == 3 * (lake + jungle * round(lake / jungle)) > plain["train_samples"]
