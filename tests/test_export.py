"""ONNX export of checkpoints, and the torch and ONNX Runtime pilots agreeing."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from models.core.pilot import Pilot
from models.core.export import read_onnx_preprocess
from models.core.preprocess import jpeg_to_input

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
    from models.core.checkpoint import load_checkpoint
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

    from models.core.export import export_onnx_bytes
    from models.core.registry import create_model, get_preprocess

    model = create_model("laksnet").train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    export_onnx_bytes(model, get_preprocess("laksnet"), "laksnet")
    assert model.training                                      # not switched to eval
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert next(model.parameters()).device.type == "cpu"


YUV_SIDE_CROP = dict(crop_top=60, crop_bottom=140, crop_left=10, crop_right=310, resize_height=66,
                     resize_width=200, color_space="yuv", mean=(100.0, 120.0, 130.0), std=(50.0, 60.0, 70.0))


@pytest.mark.parametrize("arch, spec_kw", [("laksnet", None), ("nvidia", None), ("laksnet", YUV_SIDE_CROP)])
def test_fast_frame_path_equals_the_torch_path(tmp_path, fixture_frames, arch, spec_kw):
    """The ONNX path (BGR decode, crop, resize, small color conversion, uint8 into a graph that
    normalizes) against plain torch on models.core.preprocess's chain: 1e-5 on real frames."""
    import torch

    from models.core.checkpoint import save_checkpoint
    from models.core.preprocess import FrameToModelImage, PreprocessSpec, crop_resize, decode_jpeg
    from models.core.registry import create_model, get_preprocess

    torch.manual_seed(3)
    spec = PreprocessSpec(**spec_kw) if spec_kw else get_preprocess(arch)
    path = save_checkpoint(tmp_path / "m.pt", create_model(arch), arch, {}, spec, {"test": True})
    fast, plain = Pilot(path, device="cpu", runtime="onnx"), Pilot(path, device="cpu", runtime="torch")
    frames = FrameToModelImage(spec)
    for jpeg in fixture_frames[:25]:
        assert np.array_equal(frames.fill(frames.decode(jpeg))[0], crop_resize(decode_jpeg(jpeg), spec))
    a = np.array([fast.predict_jpeg(j).raw_steering for j in fixture_frames[:25]])
    b = np.array([plain.predict_jpeg(j).raw_steering for j in fixture_frames[:25]])
    assert np.abs(a - b).max() < 1e-5 and np.std(b) > 0
    rgb = decode_jpeg(fixture_frames[7])
    assert fast.predict_frame(rgb) == pytest.approx(plain.predict_frame(rgb), abs=1e-5)
    x = torch.as_tensor(np.zeros((1, 3, *spec.input_hw), np.float32))
    assert fast.infer(x) == pytest.approx(plain.infer(x), abs=1e-5)      # the normalized-input entry


def test_fast_path_reuses_its_buffers_and_leaves_torch_threads_alone(checkpoint_path, fixture_frames):
    import torch

    before = torch.get_num_threads()
    pilot = Pilot(checkpoint_path, device="cpu", runtime="onnx", threads=1)
    assert torch.get_num_threads() == before
    buffer = pilot._frames.batch
    first = pilot.predict_jpeg(fixture_frames[0]).raw_steering
    pilot.predict_jpeg(fixture_frames[1])
    assert pilot._frames.batch is buffer
    assert pilot.predict_jpeg(fixture_frames[0]).raw_steering == first
