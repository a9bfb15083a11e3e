"""Long training in pieces (models.training.train): a run stopped by its time budget, SIGTERM or SIGKILL and
resumed from its state file ends with the same weights as one that never stopped; a resume on other
data or settings is refused; the schedule, the faster step and the learning curve."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from models.training.augment import AugmentConfig
from models.core.checkpoint import read_checkpoint_dict
from models.training.dataset import SteeringDataset, make_samples
from models.training.learning_curve import curve_path, main as curve_main, read_curve
from models.recordings.drivelog import read_recording
from models.core.registry import create_model, get_preprocess
from models.training.train import (TrainConfig, _Batches, commute_relu_pool, epoch_order, lr_factor, main, read_state_file,
                          run_training)

FIX = Path(__file__).parent / "fixtures"
ROOT = Path(__file__).resolve().parents[1]
# views, flips, photometric augmentation and dropout all on: every kind of randomness a run has
AUG = AugmentConfig(view_prob=0.5, jpeg_prob=0.3, blur_prob=0.2)


def _config(out: Path, **kw) -> TrainConfig:
    base = dict(data=[str(FIX / "lake_a_40")], arch="laksnet", epochs=2, batch_size=16, out=str(out), seed=3,
                val_fraction=0.25, block_rows=5, guard_rows=1, augment=AUG, threads=1, progress=False, plot=False,
                lr_schedule="warmup-cosine", warmup_steps=3)
    base.update(kw)
    return TrainConfig(**base)


def _weights(path: Path) -> dict:
    return read_checkpoint_dict(path)["state_dict"]


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    """The reference: the same run without a stop."""
    out = tmp_path_factory.mktemp("ref") / "ref.pt"
    result = run_training(_config(out))
    assert result.finished and result.stopped is None
    return out


def test_a_run_resumed_after_every_batch_gives_the_same_weights(tmp_path, uninterrupted):
    out = tmp_path / "pieces.pt"
    result = run_training(_config(out, time_budget_min=1e-9))     # the budget ends every session after one batch
    sessions = 1
    positions = []
    while not result.finished:
        state = read_state_file(result.state)
        positions.append((state["run"]["epoch"], state["run"]["batch"]))
        assert result.stopped.startswith("time budget")
        result = run_training(_config(out, time_budget_min=1e-9, resume=str(result.state)))
        sessions += 1
    assert sessions >= 8 and positions[:3] == [(1, 1), (1, 2), (1, 3)]
    assert _same(_weights(out), _weights(uninterrupted))
    ref, got = read_state_file(uninterrupted.with_name("ref.state.pt")), read_state_file(result.state)
    assert _same(got["model"], ref["model"])                       # the last epoch's weights too
    assert [h["train_loss"] for h in got["run"]["history"]] == [h["train_loss"] for h in ref["run"]["history"]]
    assert got["run"]["step"] == ref["run"]["step"] and got["run"]["sessions"] == sessions
    # the learning curve holds each epoch once, however many sessions wrote it
    assert [r["epoch"] for r in read_curve(curve_path(out))] == [1, 2]


def test_keep_epochs_keeps_each_epochs_weights_and_may_be_asked_for_on_resume(tmp_path, uninterrupted):
    """--keep-epochs: every epoch's own weights in <out stem>_epochNN.pt, the run itself unchanged; a run
    started without it may be resumed with it."""
    out = tmp_path / "kept.pt"
    first = run_training(_config(out, time_budget_min=1e-9))          # stopped after one batch
    assert not first.finished
    assert run_training(_config(out, keep_epochs=True, resume=str(first.state))).finished
    assert _same(_weights(out), _weights(uninterrupted))               # the same run, the same best epoch
    kept = sorted(p.name for p in tmp_path.glob("kept_epoch*.pt"))
    assert kept == ["kept_epoch01.pt", "kept_epoch02.pt"]
    ref_state = read_state_file(uninterrupted.with_name("ref.state.pt"))
    assert _same(_weights(tmp_path / "kept_epoch02.pt"), ref_state["model"])     # the last epoch's weights
    best = read_checkpoint_dict(out)["provenance"]["best_epoch"]
    assert _same(_weights(tmp_path / f"kept_epoch{best:02d}.pt"), _weights(out))
    assert not _same(_weights(tmp_path / "kept_epoch01.pt"), _weights(tmp_path / "kept_epoch02.pt"))
    assert read_checkpoint_dict(tmp_path / "kept_epoch01.pt")["provenance"]["best_epoch"] == 1


def _cli(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "models.train", "--data", str(FIX / "lake_a_40"), "--arch", "laksnet",
            "--epochs", "2", "--batch-size", "16", "--out", str(out), "--seed", "3", "--val-fraction", "0.25",
            "--block-rows", "5", "--guard-rows", "1", "--view-prob", "0.5", "--jpeg-prob", "0.3",
            "--blur-prob", "0.2", "--threads", "1", "--no-progress", "--cache-dir", "memory",
            "--lr-schedule", "warmup-cosine", "--warmup-steps", "3", *extra]


def _start_and_hit(out: Path, sig: int, writes: int, *extra: str) -> subprocess.CompletedProcess:
    """Start the CLI writing its state after every batch; send `sig` once the state was written
    `writes` times."""
    state = out.with_name(out.stem + ".state.pt")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(_cli(out, "--state-every-min", "0", *extra), cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    seen, last = 0, None
    deadline = time.monotonic() + 120
    while seen < writes and time.monotonic() < deadline and proc.poll() is None:
        if state.exists():
            mtime = state.stat().st_mtime_ns
            if mtime != last:
                seen, last = seen + 1, mtime
        time.sleep(0.005)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=120)      # EOF: every process holding the pipes (--procs ranks) ended
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def _resume_cli(out: Path) -> subprocess.CompletedProcess:
    state = out.with_name(out.stem + ".state.pt")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "models.train", "--resume", str(state), "--no-progress"], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=300)


def test_sigterm_writes_the_state_and_the_resumed_run_matches(tmp_path, uninterrupted):
    out = tmp_path / "term.pt"
    hit = _start_and_hit(out, signal.SIGTERM, writes=2)
    assert hit.returncode == 128 + signal.SIGTERM, hit.stderr[-2000:]
    assert f"resume with: python -m models.train --resume {out.with_name('term.state.pt')}" in hit.stdout
    run = read_state_file(out.with_name("term.state.pt"))["run"]
    assert not run["finished"] and (run["epoch"], run["batch"]) >= (1, 2)
    done = _resume_cli(out)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "resumed" in done.stderr and str(out) in done.stdout
    assert _same(_weights(out), _weights(uninterrupted))


def test_sigkill_between_state_writes_resumes_from_the_last_one(tmp_path, uninterrupted):
    out = tmp_path / "kill.pt"
    hit = _start_and_hit(out, signal.SIGKILL, writes=3)
    assert hit.returncode == -signal.SIGKILL
    run = read_state_file(out.with_name("kill.state.pt"))["run"]     # whole, whatever the kill interrupted
    assert not run["finished"]
    done = _resume_cli(out)
    assert done.returncode == 0, done.stderr[-2000:]
    assert _same(_weights(out), _weights(uninterrupted))
    assert not list(tmp_path.glob(".kill.state.pt.tmp-*")) or read_state_file(out.with_name("kill.state.pt"))


def test_a_resume_on_other_data_or_settings_is_refused(tmp_path, caplog):
    out = tmp_path / "r.pt"
    result = run_training(_config(out, time_budget_min=1e-9))
    with pytest.raises(ValueError, match="other data"):
        run_training(_config(out, data=[str(FIX / "jungle_a_20")], resume=str(result.state)))
    with pytest.raises(ValueError, match="other settings.*lr"):
        run_training(_config(out, lr=3e-4, resume=str(result.state)))
    with pytest.raises(ValueError, match="would change the warmup-cosine schedule"):
        run_training(_config(out, epochs=5, resume=str(result.state)))
    assert main(["--resume", str(result.state), "--data", str(FIX / "jungle_a_20")]) == 2
    assert "written for other data" in caplog.text
    assert main(["--resume", str(result.state), "--batch-size", "8"]) == 2
    assert "a resumed run keeps its settings" in caplog.text
    assert main(["--resume", str(tmp_path / "nothing.state.pt")]) == 2
    (tmp_path / "junk.state.pt").write_bytes(b"not a state")
    assert main(["--resume", str(tmp_path / "junk.state.pt")]) == 2
    assert "not a readable training state" in caplog.text


def test_schedules_are_functions_of_the_position():
    cfg = TrainConfig(data=[], epochs=4, lr_schedule="warmup-cosine", warmup_steps=10, min_lr_ratio=0.1)
    f = [lr_factor(cfg, 1 + s // 25, s, 25) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)        # linear warm-up
    assert all(a >= b for a, b in zip(f[9:], f[10:])) and f[-1] == pytest.approx(0.1, abs=1e-3)
    # "cosine" stays torch's per-epoch CosineAnnealingLR, as before
    cos = TrainConfig(data=[], epochs=5, lr_schedule="cosine")
    opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=5)
    for epoch in range(1, 6):
        assert lr_factor(cos, epoch, 0, 1) == pytest.approx(opt.param_groups[0]["lr"], abs=1e-12)
        opt.step()
        sched.step()


def test_each_epoch_serves_every_sample_once_with_its_per_sample_augmentation():
    spec = get_preprocess("laksnet")
    ds = SteeringDataset(make_samples(read_recording(FIX / "lake_a_40").rows[:12], 0.2), spec, AUG, seed=5)
    ds.set_epoch(2)
    order = epoch_order(len(ds), 5, 2)
    assert sorted(order.tolist()) == list(range(len(ds)))
    assert not np.array_equal(order, epoch_order(len(ds), 5, 3))       # a new order each epoch
    batches = list(_Batches(order, 8, start=2))
    assert [i for b in batches for i in b] == order[16:].tolist()      # a resumed epoch skips what it did
    loader = torch.utils.data.DataLoader(ds, batch_sampler=_Batches(order, 8))
    for idx, (images, steering) in zip(_Batches(order, 8), loader):
        for j, i in enumerate(idx):
            img, s = ds[i]
            assert torch.equal(images[j], img) and steering[j] == s
    # two processes: disjoint halves of the same permutation, padded to equal length
    r0, r1 = epoch_order(len(ds), 5, 2, 0, 2), epoch_order(len(ds), 5, 2, 1, 2)
    assert len(r0) == len(r1) and set(r0) | set(r1) == set(range(len(ds)))


@pytest.mark.parametrize("arch", ["laksnet", "ablation_3conv_3x3"])
def test_the_fast_step_computes_the_same_numbers(arch):
    spec = get_preprocess(arch)
    ds = SteeringDataset(make_samples(read_recording(FIX / "lake_a_40").rows[:6], 0.2), spec)
    x = torch.stack([ds[i][0] for i in range(len(ds))]).permute(0, 3, 1, 2).float() / 255.0
    torch.manual_seed(0)
    plain = create_model(arch, dropout=0.0).train()
    fast = create_model(arch, dropout=0.0).train()
    fast.load_state_dict(plain.state_dict())
    assert commute_relu_pool(fast) >= 2
    assert list(fast.state_dict()) == list(plain.state_dict())          # checkpoints unchanged
    for model, inp in ((plain, x), (fast, x)):
        model.zero_grad()
        model(inp).square().sum().backward()
    assert torch.equal(fast(x), plain(x))                               # pool-then-ReLU: the same numbers
    for (name, a), (_, b) in zip(plain.named_parameters(), fast.named_parameters()):
        assert torch.equal(a.grad, b.grad), name
    cl = fast.to(memory_format=torch.channels_last)                     # channels-last: float rounding only
    assert torch.allclose(cl(x.contiguous(memory_format=torch.channels_last)), plain(x), rtol=1e-5, atol=1e-6)


def test_the_learning_curve_and_its_plot(tmp_path, uninterrupted, capsys):
    rows = read_curve(curve_path(uninterrupted))
    assert [r["epoch"] for r in rows] == [1, 2] and rows[1]["step"] > rows[0]["step"] > 0
    assert all(math.isfinite(r["val_loss"]) and r["val_zero_mse"] > 0 and r["samples_per_s"] > 0 for r in rows)
    assert rows[1]["samples_seen"] == 2 * rows[0]["samples_seen"]
    assert 0 < rows[1]["lr"] < rows[0]["lr"]                             # warm-up then cosine decay
    png = tmp_path / "curve.png"
    assert curve_main([str(curve_path(uninterrupted)), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "bad.jsonl").write_text("{not json\n")
    assert curve_main([str(tmp_path / "bad.jsonl"), "--out", str(png)]) == 2


def test_a_two_process_ddp_run_resumed_matches_the_uninterrupted_one(tmp_path):
    """torchrun with 2 CPU processes: each rank's RNG state and running epoch sums go into the
    state (a resume once restored rank 0's sums on both ranks: the weights matched, the epoch's
    train loss did not)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    torchrun = [str(Path(sys.executable).with_name("torchrun")), "--standalone", "--nproc_per_node=2", "-m",
                "models.training.train"]
    args = ["--data", str(FIX / "lake_a_40"), "--epochs", "1", "--batch-size", "8", "--val-fraction", "0.25",
            "--block-rows", "5", "--guard-rows", "1", "--threads", "1", "--no-progress", "--device", "cpu",
            "--cache-dir", "memory", "--seed", "2"]

    def run(*extra):
        proc = subprocess.run(torchrun + list(extra), cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return proc

    run(*args, "--out", str(tmp_path / "ref.pt"))
    run(*args, "--out", str(tmp_path / "p.pt"), "--time-budget-min", "1e-9")
    state = read_state_file(tmp_path / "p.state.pt")
    assert (state["world_size"], state["run"]["batch"], len(state["run"]["sums_per_rank"])) == (2, 1, 2)
    run("--resume", str(tmp_path / "p.state.pt"), "--time-budget-min", "0")      # 0: no budget this time
    assert _same(_weights(tmp_path / "p.pt"), _weights(tmp_path / "ref.pt"))
    ref = read_state_file(tmp_path / "ref.state.pt")["run"]["history"]
    got = read_state_file(tmp_path / "p.state.pt")["run"]["history"]
    assert [h["train_loss"] for h in got] == [h["train_loss"] for h in ref]


def test_a_state_written_before_a_setting_existed_resumes_with_its_default(tmp_path):
    """A state file from an older version lacks the settings added since (here loop_side_views):
    they count as their defaults, so the run resumes; a changed setting is still refused."""
    from models.training.train import write_state_file

    out = tmp_path / "old.pt"
    result = run_training(_config(out, time_budget_min=1e-9))
    state = read_state_file(result.state)
    del state["config"]["loop_side_views"]
    write_state_file(Path(result.state), state)
    assert run_training(_config(out, resume=str(result.state))).finished
    state = read_state_file(result.state)
    del state["config"]["loop_side_views"]
    write_state_file(Path(result.state), state)
    with pytest.raises(ValueError, match="other settings.*loop_side_views"):
        run_training(_config(out, loop_side_views=True, resume=str(result.state)))


def test_a_finished_constant_lr_run_is_extended_by_more_epochs(tmp_path):
    one = _config(tmp_path / "x.pt", epochs=1, lr_schedule="constant", augment=AugmentConfig.none())
    first = run_training(one)
    assert first.finished
    more = run_training(_config(tmp_path / "x.pt", epochs=2, lr_schedule="constant", augment=AugmentConfig.none(),
                                resume=str(first.state)))
    ref = run_training(_config(tmp_path / "y.pt", epochs=2, lr_schedule="constant", augment=AugmentConfig.none()))
    assert more.finished and read_state_file(more.state)["run"]["sessions"] == 2
    assert _same(read_state_file(more.state)["model"], read_state_file(ref.state)["model"])


# ---------------------------------------------------------------- --procs N: local data-parallel processes
def test_procs_2_trains_the_same_global_batches_as_one_process(tmp_path):
    """Two processes each take half of every batch (the epoch's permutation dealt out round-robin)
    and DDP averages their gradients: with dropout off (its masks are drawn per process), the
    losses and weights are one process's to float rounding, augmentation included."""
    kw = dict(arch_args={"dropout": 0.0}, lr_schedule="constant", cache_dir=str(tmp_path / "cache"))
    one = run_training(_config(tmp_path / "one.pt", **kw))
    two = run_training(_config(tmp_path / "two.pt", procs=2, **kw))
    a, b = read_state_file(one.state), read_state_file(two.state)
    assert (a["world_size"], b["world_size"], b["config"]["procs"]) == (1, 2, 2)
    assert a["run"]["step"] == b["run"]["step"] > 2                        # the same number of global batches
    for key in ("train_loss", "val_loss"):
        assert [h[key] for h in b["run"]["history"]] == pytest.approx([h[key] for h in a["run"]["history"]], rel=1e-5)
    for k, w in a["model"].items():
        assert torch.allclose(b["model"][k], w, atol=5e-3), k
    # a wrong split shows: each process taking a whole --batch-size (twice the global batch) is far off
    wide = read_state_file(run_training(_config(tmp_path / "wide.pt", batch_size=32, **kw)).state)
    assert abs(wide["run"]["history"][0]["train_loss"] - a["run"]["history"][0]["train_loss"]) > 1e-4


def test_procs_2_sigterm_to_the_launcher_and_its_sigkill_both_resume_to_the_same_weights(tmp_path):
    """SIGTERM reaches the launcher only; it forwards it to both ranks, which write the state and
    stop. A SIGKILLed launcher is noticed by the ranks at their next batch: they write the state
    too. Either state resumes (with its --procs 2) to the weights of the run that never stopped."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    ref = subprocess.run(_cli(tmp_path / "ref.pt", "--procs", "2"), cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr[-2000:]
    for sig, name in ((signal.SIGTERM, "term"), (signal.SIGKILL, "kill")):
        out = tmp_path / f"{name}.pt"
        hit = _start_and_hit(out, sig, 2, "--procs", "2")
        assert hit.returncode == (128 + signal.SIGTERM if sig == signal.SIGTERM else -signal.SIGKILL), hit.stderr[-2000:]
        state = read_state_file(out.with_name(f"{name}.state.pt"))
        assert state["world_size"] == 2 and not state["run"]["finished"]
        assert ("stopped by the SIGTERM" if sig == signal.SIGTERM else "end of the --procs launcher") in hit.stderr
        done = _resume_cli(out)
        assert done.returncode == 0, done.stderr[-2000:]
        assert "resumed" in done.stderr
        assert _same(_weights(out), _weights(tmp_path / "ref.pt")), name


def test_procs_errors_are_one_line(tmp_path):
    with pytest.raises(ValueError, match="does not split into --procs 2"):
        run_training(_config(tmp_path / "x.pt", batch_size=15, procs=2))
    with pytest.raises(ValueError, match="recording not found"):          # raised in a rank, reported here
        run_training(_config(tmp_path / "x.pt", data=[str(tmp_path / "nothing")], procs=2))
    with pytest.raises(SystemExit):
        main(["--data", str(FIX / "lake_a_40"), "--procs", "two"])


# ---------------------------------------------------------------- the main process alone, the others waiting
def _main_process_late(arg):
    """Both processes gather once; the main one comes `late_s` late, as it does after its selection closed loop."""
    from models.training.distributed import all_gather_objects, cleanup, init_distributed

    timeout_s, late_s, marks = arg
    ctx = init_distributed("cpu", timeout_s=timeout_s)
    Path(marks, f"joined{ctx.rank}").touch()          # past the start-up: what follows is the wait
    try:
        if ctx.is_main:
            time.sleep(late_s)
        return all_gather_objects(ctx.rank, ctx)
    finally:
        cleanup(ctx)


def test_the_other_processes_wait_for_the_main_one_as_long_as_the_timeout_says(tmp_path):
    """A 2-process run whose main process ran the epoch's selection loop alone for longer than the
    process group's timeout (5 min then) lost its other rank ('Timed out waiting ... for send') and
    then itself. The wait is the group's timeout: within it the gather completes, past it the run fails."""
    from models.training.distributed import LaunchError, launch_local

    ok, short = tmp_path / "ok", tmp_path / "short"
    ok.mkdir()
    short.mkdir()
    assert launch_local(_main_process_late, (60.0, 3.0, str(ok)), 2, timeout_s=120) == [0, 1]
    with pytest.raises(LaunchError):
        launch_local(_main_process_late, (3.0, 10.0, str(short)), 2, timeout_s=120)
    # both processes had joined the group, so the run failed in the wait, not in its start-up
    assert sorted(p.name for p in short.iterdir()) == ["joined0", "joined1"]


def test_the_training_processes_get_the_configured_timeout(monkeypatch):
    import models.training.train as train

    seen = []

    class Stop(Exception):
        """Raised before training starts: only the call is under test."""

    def fake_init(device_type, timeout_s):
        seen.append(timeout_s)
        raise Stop

    monkeypatch.setattr(train, "init_distributed", fake_init)
    for minutes in (TrainConfig(data=[]).dist_timeout_min, 0.5):
        with pytest.raises(Stop):
            train._run_process(_config(Path("unused.pt"), dist_timeout_min=minutes))
    assert seen == [180 * 60, 30] and TrainConfig(data=[]).dist_timeout_min >= 60
    # and a resumed run may be given another one
    assert "dist_timeout_min" in train.RESUME_MAY_CHANGE
