"""The classic bug of this field: training and driving preprocess a frame differently (BGR vs
RGB, another crop). Here the same JPEG, read from a recording by the training pipeline and
received over the wire as base64 telemetry by the drive server, must give the same model
input bit for bit, for every architecture's spec."""
from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
import pytest
import torch

from models.core.pilot import Pilot
from drive_server.protocol import format_telemetry, parse_telemetry
from models.core.checkpoint import save_checkpoint
from models.training.dataset import SteeringDataset, make_samples
from models.core.preprocess import PreprocessSpec
from models.recordings.drivelog import read_recording
from models.core.registry import create_model, get_preprocess
from models.training.train import _batch_to_input as batch_to_input  # the exact training path

FIXTURE = Path(__file__).parent / "fixtures" / "lake_a_40"

SPECS = {
    "laksnet": get_preprocess("laksnet"),
    "nvidia": get_preprocess("nvidia"),
    # a YUV spec with a side crop, so color conversion and horizontal crop are covered too
    "laksnet_yuv": PreprocessSpec(crop_top=60, crop_bottom=140, crop_left=10, crop_right=310,
                                  resize_height=66, resize_width=200, color_space="yuv",
                                  mean=(100.0, 120.0, 130.0), std=(50.0, 60.0, 70.0)),
}


def _training_inputs(spec: PreprocessSpec) -> tuple[torch.Tensor, list[Path]]:
    rows = read_recording(FIXTURE).rows[:12]
    samples = make_samples(rows, side_cameras=False)
    ds = SteeringDataset(samples, spec)          # no augmentation: what validation sees
    images = torch.stack([ds[i][0] for i in range(len(ds))])
    return batch_to_input(images, spec, "cpu"), [s.path for s in ds.samples]


def _served_inputs(spec: PreprocessSpec, arch: str, paths: list[Path], tmp_path: Path) -> torch.Tensor:
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "m.pt", create_model(arch), arch, {}, spec, {"test": True})
    pilot = Pilot(ckpt, device="cpu", runtime="torch")
    seen: list[torch.Tensor] = []
    real_infer = pilot.infer
    pilot.infer = lambda x: (seen.append(torch.as_tensor(x).clone()), real_infer(x))[1]
    for path in paths:
        fields = format_telemetry(0.0, 0.0, 10.0, path.read_bytes())   # as the simulator sends it
        assert base64.b64decode(fields["image"]) == path.read_bytes()
        telemetry = parse_telemetry(fields)
        pilot.predict_jpeg(telemetry.jpeg)
    return torch.cat(seen)


@pytest.mark.parametrize("name", sorted(SPECS))
def test_recording_and_socket_give_identical_model_input(name, tmp_path):
    spec = SPECS[name]
    arch = "nvidia" if name == "nvidia" else "laksnet"
    train_x, paths = _training_inputs(spec)
    served_x = _served_inputs(spec, arch, paths, tmp_path)
    assert train_x.shape == served_x.shape == (len(paths), 3, *spec.input_hw)
    assert torch.equal(train_x, served_x), "training and serving preprocess the same JPEG differently"


def test_channel_order_mistake_would_be_caught():
    """Guard: the comparison above is sensitive to a BGR/RGB swap on these real frames."""
    spec = SPECS["laksnet"]
    x, _ = _training_inputs(spec)
    assert not torch.equal(x, x.flip(1))
    assert float((x - x.flip(1)).abs().mean()) > 0.01


@pytest.mark.parametrize("name", sorted(SPECS))
def test_onnx_frame_path_feeds_the_training_image_bit_for_bit(name, tmp_path):
    """The default ONNX path feeds the uint8 model image (normalized inside the graph, by the
    same operations as to_input_tensor): that image equals training's, bit for bit."""
    spec = SPECS[name]
    arch = "nvidia" if name == "nvidia" else "laksnet"
    rows = read_recording(FIXTURE).rows[:12]
    ds = SteeringDataset(make_samples(rows, side_cameras=False), spec)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "m.pt", create_model(arch), arch, {}, spec, {"test": True})
    pilot = Pilot(ckpt, device="cpu", runtime="onnx")
    for i, sample in enumerate(ds.samples):
        telemetry = parse_telemetry(format_telemetry(0.0, 0.0, 10.0, sample.path.read_bytes()))
        pilot.predict_jpeg(telemetry.jpeg)
        assert np.array_equal(pilot._frames.batch[0], ds[i][0].numpy()), f"frame {i}"
