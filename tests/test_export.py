"""ONNX export of checkpoints, and the torch and ONNX Runtime pilots agreeing."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from models.pilot import Pilot
from models.export import read_onnx_preprocess
from models.preprocess import jpeg_to_input

from conftest import make_checkpoint, run_cli


@pytest.fixture(scope="module")
def pilots(checkpoint_path):
    return Pilot(checkpoint_path, device="cpu", runtime="torch"), Pilot(checkpoint_path, device="cpu", runtime="onnx")


def test_torch_and_onnx_give_the_same_steering(pilots, fixture_frames, offline_predictions):
    torch_pilot, onnx_pilot = pilots
    assert (torch_pilot.runtime, onnx_pilot.runtime) == ("torch", "onnx")
    a = np.array([torch_pilot.predict_jpeg(j).steering for j in fixture_frames])
    b = np.array([onnx_pilot.predict_jpeg(j).steering for j in fixture_frames])
    assert np.abs(a - b).max() < 1e-5
    assert np.abs(a - np.array(offline_predictions)).max() < 1e-5
    assert np.std(a) > 0       # the frames really differ, so agreement means something


def test_pilot_uses_the_checkpoint_preprocessing(tmp_path, fixture_frames):
    """An NVIDIA checkpoint (70x320 crop, no resize) runs through its own spec, not LaksNet's."""
    path = make_checkpoint(tmp_path / "nvidia.pt", arch="nvidia", seed=1)
    pilot = Pilot(path, device="cpu", runtime="onnx")
    assert pilot.spec.input_hw == (70, 320)
    x = jpeg_to_input(fixture_frames[0], pilot.spec)
    import torch
    with torch.no_grad():
        expected = float(pilot.model(x)[0, 0])
    assert pilot.predict_jpeg(fixture_frames[0]).raw_steering == pytest.approx(expected, abs=1e-5)


def test_steering_is_clamped(checkpoint_path, fixture_frames):
    pilot = Pilot(checkpoint_path, device="cpu", runtime="torch")
    with __import__("torch").no_grad():
        pilot.model.head[-1].bias.add_(50.0)       # push the output far outside [-1, 1]
    pred = pilot.predict_jpeg(fixture_frames[0])
    assert pred.raw_steering > 1 and pred.steering == 1.0


def test_export_cli_writes_onnx_with_preprocessing_metadata(tmp_path, checkpoint_path, fixture_frames,
                                                           offline_predictions):
    out = tmp_path / "laksnet.onnx"
    res = run_cli("-m", "models.export", str(checkpoint_path), "--onnx", str(out))
    assert res.returncode == 0, res.stderr
    spec = read_onnx_preprocess(out)
    from models.checkpoint import load_checkpoint
    assert spec == load_checkpoint(checkpoint_path).preprocess
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    x = jpeg_to_input(fixture_frames[2], spec).numpy()
    y = sess.run(None, {sess.get_inputs()[0].name: x})[0]
    assert float(y[0, 0]) == pytest.approx(offline_predictions[2], abs=1e-5)


def test_export_cli_refuses_a_non_checkpoint(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    res = run_cli("-m", "models.export", str(bad), "--onnx", str(tmp_path / "x.onnx"))
    assert res.returncode == 2 and "error:" in res.stderr and not (tmp_path / "x.onnx").exists()


def test_export_leaves_the_callers_model_as_it_was():
    import torch

    from models.export import export_onnx_bytes
    from models.registry import create_model, get_preprocess

    model = create_model("laksnet").train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    export_onnx_bytes(model, get_preprocess("laksnet"), "laksnet")
    assert model.training                                      # not switched to eval
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert next(model.parameters()).device.type == "cpu"
