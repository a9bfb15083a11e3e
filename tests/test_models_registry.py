"""Every registered architecture builds, runs on its own input shape and gives one value per image."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from models import create_model, get_preprocess, list_models
from models.core.backbones import BACKBONES
from models.training.dataset import load_model_image
from models.core.preprocess import decode_jpeg, to_input_tensor

FIX = Path(__file__).parent / "fixtures"
FRAME = FIX / "lake_a_40" / "IMG" / "center_2018_07_16_17_12_41_135.jpg"
ABLATION_NAMES = ("ablation_7conv_3x3", "ablation_5conv_5x5", "ablation_5conv_3x7x7_2x5x5",
                  "ablation_3conv_7x7", "ablation_3conv_3x3")


def test_registry_has_the_papers_models():
    names = set(list_models())
    assert {"laksnet", "nvidia", *BACKBONES, *ABLATION_NAMES} <= names
    assert len(BACKBONES) == 10   # the nine of the paper, ResNet50 and ResNeXt50 both named


@pytest.mark.parametrize("name", list_models())
def test_model_forward_on_a_real_frame(name):
    torch.manual_seed(0)
    spec = get_preprocess(name)
    x = to_input_tensor(load_model_image(FRAME, spec), spec)
    assert x.shape == (1, 3, *spec.input_hw)
    model = create_model(name).eval()
    with torch.no_grad():
        y = model(x)
    assert y.shape == (1, 1) and torch.isfinite(y).all()


@pytest.mark.parametrize("name,params", [("laksnet", 274_017), ("nvidia", 559_419)])
def test_parameter_counts(name, params):
    assert sum(p.numel() for p in create_model(name).parameters()) == params


def test_ablations_differ_only_in_their_conv_stack():
    heads = set()
    for name in ABLATION_NAMES:
        m = create_model(name)
        kernels = [c.kernel_size[0] for c in m.features if isinstance(c, torch.nn.Conv2d)]
        assert tuple(kernels) == m.kernels
        heads.add(tuple(p.shape for p in m.head.parameters()))
        assert get_preprocess(name) == get_preprocess("laksnet")
    assert heads == {((256, 576), (256,), (1, 256), (1,))}
    assert [len(create_model(n).kernels) for n in ABLATION_NAMES] == [7, 5, 5, 3, 3]
    assert create_model("ablation_5conv_3x7x7_2x5x5").kernels == (7, 7, 7, 5, 5)


def test_backbone_preprocessing_uses_imagenet_statistics_in_pixel_units():
    spec = get_preprocess("resnet50")
    assert spec.input_hw == (224, 224) and spec.mean[0] == pytest.approx(123.675) and spec.std[2] == pytest.approx(57.375)
    assert get_preprocess("xception").input_hw == (299, 299)
    assert get_preprocess("nasnetlarge").input_hw == (331, 331)


def test_backbone_loads_local_imagenet_weights_before_replacing_the_head(tmp_path):
    import torchvision
    torch.manual_seed(1)
    imagenet = torchvision.models.squeezenet1_1(weights=None)       # stands in for a downloaded file
    path = tmp_path / "squeezenet1_1-imagenet.pth"
    torch.save(imagenet.state_dict(), path)
    model = create_model("squeezenet", weights_path=str(path))
    assert torch.equal(model.features[0].weight, imagenet.features[0].weight)
    assert model.classifier[1].out_channels == 1
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        create_model("squeezenet", weights_path=str(tmp_path / "missing.pth"))
    torch.save(torchvision.models.alexnet(weights=None).state_dict(), tmp_path / "alexnet.pth")
    with pytest.raises(ValueError, match="does not match"):
        create_model("squeezenet", weights_path=str(tmp_path / "alexnet.pth"))


def test_squeezenet_head_can_predict_left_steering():
    # torchvision's classifier ends in ReLU, which would make every prediction >= 0.
    model = create_model("squeezenet").eval()
    with torch.no_grad():
        model.classifier[1].bias.fill_(-5.0)
        y = model(torch.zeros(1, 3, 224, 224))
    assert y.item() < 0


def test_the_decoder_gives_rgb_not_bgr():
    # The sky at the top of a real lake frame is blue > red; OpenCV's own order would swap them.
    # (That a recording and the socket give the same input bit for bit: tests/test_same_input.py.)
    rgb = decode_jpeg(FRAME.read_bytes())
    assert rgb.shape == (160, 320, 3)
    assert rgb[:20, :, 2].mean() > rgb[:20, :, 0].mean() + 10
