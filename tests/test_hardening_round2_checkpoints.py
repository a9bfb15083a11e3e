"""Issue 18: checkpoints that pass weights_only but hurt (inflating zip entries, tensors hidden in
the provenance, a model input of 20000x20000, a normalization that makes every output full lock)
are refused at start-up in one line, before they cost memory."""
from __future__ import annotations

import zipfile

import pytest
import torch

import models.core.checkpoint as checkpoint_module
from models.core.checkpoint import CheckpointError, read_checkpoint_dict
from models.core.pilot import Pilot

from conftest import run_cli


def _rewrite(src, dst, change):
    payload = read_checkpoint_dict(src)
    change(payload)
    torch.save(payload, dst)
    return dst


def _deflated(src, dst):
    """The same archive with every entry deflate-compressed (torch.load inflates them)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, zin.read(info.filename))
    return dst


BIG_MIB = 64


def _tensor_in_provenance(mib: int):
    def change(p):
        p["provenance"]["notes"] = {"hidden": torch.zeros(mib << 18)}       # mib MiB of float32 zeros
    return change


def test_a_deflated_checkpoint_is_refused_without_inflating_it(tmp_path, checkpoint_path):
    stored = _rewrite(checkpoint_path, tmp_path / "stored.pt", _tensor_in_provenance(BIG_MIB))
    bomb = _deflated(stored, tmp_path / "bomb.pt")
    assert bomb.stat().st_size < 2 << 20 < BIG_MIB << 20        # a small file that inflates to 64 MiB
    with pytest.raises(CheckpointError) as err:
        read_checkpoint_dict(bomb)
    assert "compressed zip entries" in str(err.value) and "\n" not in str(err.value)


def test_the_uncompressed_size_is_capped_before_loading(tmp_path, checkpoint_path, monkeypatch):
    big = _rewrite(checkpoint_path, tmp_path / "big.pt", _tensor_in_provenance(BIG_MIB))
    monkeypatch.setattr(checkpoint_module, "MAX_CHECKPOINT_BYTES", 32 << 20)
    loaded = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **k: loaded.append(a) or real_load(*a, **k))
    with pytest.raises(CheckpointError) as err:
        read_checkpoint_dict(big)
    assert "above the limit of 32 MiB" in str(err.value)
    assert loaded == []                   # refused from the zip directory, nothing was loaded


def test_no_tensor_in_the_provenance(tmp_path, checkpoint_path):
    bad = _rewrite(checkpoint_path, tmp_path / "bad.pt", _tensor_in_provenance(1))
    with pytest.raises(CheckpointError) as err:
        read_checkpoint_dict(bad)
    assert "tensors outside state_dict" in str(err.value) and "provenance.notes.hidden" in str(err.value)


def test_a_huge_model_input_is_refused_before_any_frame_is_made(tmp_path, checkpoint_path):
    def huge(p):
        p["preprocess"]["resize_height"] = p["preprocess"]["resize_width"] = 20000
    bad = _rewrite(checkpoint_path, tmp_path / "bad.pt", huge)
    with pytest.raises(CheckpointError) as err:
        Pilot(bad, device="cpu", runtime="torch")
    assert "resize_height 20000" in str(err.value) and "1..1024" in str(err.value)


def test_raw_outputs_far_outside_the_steering_range_are_refused(tmp_path, checkpoint_path):
    def mean_1e30(p):
        p["preprocess"]["mean"] = [1e30, 1e30, 1e30]
    bad = _rewrite(checkpoint_path, tmp_path / "bad.pt", mean_1e30)
    with pytest.raises(CheckpointError) as err:
        Pilot(bad, device="cpu", runtime="torch")
    assert "far outside [-1, 1]" in str(err.value)


def test_the_server_refuses_an_inflating_checkpoint_in_one_line_exit_2(tmp_path, checkpoint_path):
    bomb = _deflated(checkpoint_path, tmp_path / "bomb.pt")
    res = run_cli("-m", "drive_server", "--model", str(bomb), "--port", "0", "--log-dir", str(tmp_path / "runs"))
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "compressed zip entries" in lines[0] and "Traceback" not in res.stderr
