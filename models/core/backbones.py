"""The paper's nine ImageNet backbones (plus ResNet50, which its table also names) with a
one-output steering regression head.

torchvision provides alexnet, googlenet, mobilenet_v2, resnet50, resnext50 (resnext50_32x4d),
squeezenet (squeezenet1_1), densenet201, resnet101; timm provides xception (`legacy_xception`,
the original Chollet Xception that Keras ships) and nasnetlarge (`nasnetalarge`).

Nothing is ever downloaded (pretrained=False / weights=None). `weights_path` loads a local
ImageNet state_dict (the file torchvision or timm would download, 1000-class head included)
with torch.load(weights_only=True) before the head is replaced by the 1-output regression
layer; without it the network trains from scratch.

Preprocessing: the road crop of LaksNet/NVIDIA (rows 65-134 of the 160x320 frame) resized to
the backbone's native input size (224x224; 299 for Xception; 331 for NASNetLarge; the crop is
stretched vertically, as Keras' applications do with `target_size`), RGB, normalized with the
mean/std its ImageNet weights were trained with, in 0..255 pixel units (torchvision: ImageNet
mean/std; timm's xception/nasnetalarge: 0.5/0.5).
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn

from models.core.preprocess import ROAD_CROP_ROWS, PreprocessSpec
from models.core.registry import register_model

IMAGENET_MEAN_255 = (0.485 * 255, 0.456 * 255, 0.406 * 255)
IMAGENET_STD_255 = (0.229 * 255, 0.224 * 255, 0.225 * 255)
INCEPTION_MEAN_255 = (127.5, 127.5, 127.5)
INCEPTION_STD_255 = (127.5, 127.5, 127.5)


def _spec(size: int, mean=IMAGENET_MEAN_255, std=IMAGENET_STD_255) -> PreprocessSpec:
    return PreprocessSpec(*ROAD_CROP_ROWS, resize_height=size, resize_width=size,
                          color_space="rgb", mean=tuple(mean), std=tuple(std))


def _load_weights(model: nn.Module, weights_path: str | Path | None) -> None:
    if weights_path is None:
        return
    path = Path(weights_path)
    if not path.is_file():
        raise FileNotFoundError(f"ImageNet weights file not found: {path} (nothing is downloaded)")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches
        raise ValueError(f"{path} does not match {type(model).__name__}: {str(exc).splitlines()[1].strip()}") from None
    if missing or unexpected:
        raise ValueError(f"{path} does not match {type(model).__name__}: missing {list(missing)[:5]}, "
                         f"unexpected {list(unexpected)[:5]}")


def _tv(name: str):
    import torchvision.models as tvm
    return getattr(tvm, name)


def _tv_model(name: str, weights_path, **kw) -> nn.Module:
    model = _tv(name)(weights=None, **kw)
    _load_weights(model, weights_path)
    return model


@register_model("alexnet", _spec(224), "AlexNet (torchvision) + 1-output head, 224x224")
def alexnet(weights_path: str | None = None) -> nn.Module:
    m = _tv_model("alexnet", weights_path)
    m.classifier[6] = nn.Linear(m.classifier[6].in_features, 1)
    return m


@register_model("googlenet", _spec(224), "GoogLeNet / Inception v1 (torchvision) + 1-output head, 224x224")
def googlenet(weights_path: str | None = None) -> nn.Module:
    pretrained = weights_path is not None
    # The ImageNet file has the auxiliary classifiers; build them to load it, then drop them.
    # transform_input re-normalizes ImageNet-normalized input the way the released weights expect.
    m = _tv_model("googlenet", weights_path, aux_logits=pretrained, transform_input=pretrained,
                  init_weights=not pretrained)
    m.aux_logits, m.aux1, m.aux2 = False, None, None
    m.fc = nn.Linear(m.fc.in_features, 1)
    return m


@register_model("mobilenet_v2", _spec(224), "MobileNetV2 (torchvision) + 1-output head, 224x224")
def mobilenet_v2(weights_path: str | None = None) -> nn.Module:
    m = _tv_model("mobilenet_v2", weights_path)
    m.classifier[1] = nn.Linear(m.classifier[1].in_features, 1)
    return m


def _resnet_like(name: str, weights_path) -> nn.Module:
    m = _tv_model(name, weights_path)
    m.fc = nn.Linear(m.fc.in_features, 1)
    return m


@register_model("resnet50", _spec(224), "ResNet50 (torchvision) + 1-output head, 224x224")
def resnet50(weights_path: str | None = None) -> nn.Module:
    return _resnet_like("resnet50", weights_path)


@register_model("resnext50", _spec(224), "ResNeXt50 32x4d (torchvision) + 1-output head, 224x224")
def resnext50(weights_path: str | None = None) -> nn.Module:
    return _resnet_like("resnext50_32x4d", weights_path)


@register_model("resnet101", _spec(224), "ResNet101 (torchvision) + 1-output head, 224x224")
def resnet101(weights_path: str | None = None) -> nn.Module:
    return _resnet_like("resnet101", weights_path)


@register_model("squeezenet", _spec(224), "SqueezeNet 1.1 (torchvision) + 1-output head, 224x224")
def squeezenet(weights_path: str | None = None) -> nn.Module:
    m = _tv_model("squeezenet1_1", weights_path)
    # torchvision's head is conv(512->classes), ReLU, global pool: the ReLU would forbid left
    # (negative) steering, so the head here is conv(512->1) and global average pooling only.
    m.classifier[1] = nn.Conv2d(m.classifier[1].in_channels, 1, kernel_size=1)
    m.classifier[2] = nn.Identity()
    m.num_classes = 1
    return m


@register_model("densenet201", _spec(224), "DenseNet201 (torchvision) + 1-output head, 224x224")
def densenet201(weights_path: str | None = None) -> nn.Module:
    m = _tv_model("densenet201", weights_path)
    m.classifier = nn.Linear(m.classifier.in_features, 1)
    return m


def _timm_model(name: str, weights_path) -> nn.Module:
    import timm
    m = timm.create_model(name, pretrained=False, num_classes=1000)
    _load_weights(m, weights_path)
    m.reset_classifier(1)
    return m


@register_model("xception", _spec(299, INCEPTION_MEAN_255, INCEPTION_STD_255),
                "Xception (timm legacy_xception) + 1-output head, 299x299")
def xception(weights_path: str | None = None) -> nn.Module:
    return _timm_model("legacy_xception", weights_path)


@register_model("nasnetlarge", _spec(331, INCEPTION_MEAN_255, INCEPTION_STD_255),
                "NASNet-A Large (timm nasnetalarge) + 1-output head, 331x331")
def nasnetlarge(weights_path: str | None = None) -> nn.Module:
    return _timm_model("nasnetalarge", weights_path)


BACKBONES = ("alexnet", "googlenet", "mobilenet_v2", "resnet50", "resnext50", "squeezenet", "densenet201",
             "nasnetlarge", "resnet101", "xception")
