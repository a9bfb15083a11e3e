"""LaksNet (Polamreddy & Zhang), reconstructed from its parameter count (274,017).

4 unpadded stride-1 convs (3x3, 3x3, 3x3, 5x5; 16, 32, 64, 64 filters), each followed by
ReLU and 2x2 max-pool; dropout after the last conv block and after FC1; FC 576 -> 256 -> 1.
On a 66x200 input the feature map is 64x1x9 = 576 (derivation in docs/models.md).
"""
from __future__ import annotations

import torch
import torch.nn as nn

from models.core.preprocess import ROAD_CROP_ROWS, PreprocessSpec
from models.core.registry import register_model

LAKSNET_PREPROCESS = PreprocessSpec(*ROAD_CROP_ROWS, resize_height=66, resize_width=200,
                                    color_space="rgb")


class LaksNet(nn.Module):
    def __init__(self, dropout: float = 0.5):
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 3
        for out_ch, k in ((16, 3), (32, 3), (64, 3), (64, 5)):
            layers += [nn.Conv2d(in_ch, out_ch, k), nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            in_ch = out_ch
        self.features = nn.Sequential(*layers, nn.Dropout(dropout))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(576, 256), nn.ReLU(inplace=True),
                                  nn.Dropout(dropout), nn.Linear(256, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


@register_model("laksnet", LAKSNET_PREPROCESS, "LaksNet, 274,017 parameters, 66x200 RGB input")
def laksnet(dropout: float = 0.5) -> nn.Module:
    return LaksNet(dropout=dropout)
