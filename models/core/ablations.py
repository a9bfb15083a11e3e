"""The five conv-stack ablations of the paper's Table 4, as LaksNet variants (66x200 RGB input,
LaksNet's preprocessing).

The paper gives only the number of conv layers and their kernel sizes. Choices made here so
that every configuration fits the 66x200 input and differs from the others ONLY in its conv
stack:
- every conv is stride 1 with "same" padding (k // 2), so kernel size changes the receptive
  field, not the map size (seven unpadded 3x3 convs with a pool after each cannot fit 66 rows);
- ReLU after each conv; a 2x2 max-pool after each of the first four convs, as LaksNet has four
  pooled blocks (66x200 -> 33x100 -> 16x50 -> 8x25 -> 4x12); convs after the fourth keep 4x12;
- filters 16, 32, 64, 64, then 64 for every further layer (LaksNet's widths);
- then adaptive average pooling to 1x9 so the head is LaksNet's exactly: dropout,
  FC 576 -> 256, ReLU, dropout, FC 256 -> 1.

Names: ablation_7conv_3x3, ablation_5conv_5x5, ablation_5conv_3x7x7_2x5x5 (three 7x7 then two
5x5), ablation_3conv_7x7, ablation_3conv_3x3.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from models.core.laksnet import LAKSNET_PREPROCESS
from models.core.registry import register_model

WIDTHS = (16, 32, 64, 64)
POOLED_LAYERS = 4

ABLATIONS: dict[str, tuple[int, ...]] = {
    "ablation_7conv_3x3": (3, 3, 3, 3, 3, 3, 3),
    "ablation_5conv_5x5": (5, 5, 5, 5, 5),
    "ablation_5conv_3x7x7_2x5x5": (7, 7, 7, 5, 5),
    "ablation_3conv_7x7": (7, 7, 7),
    "ablation_3conv_3x3": (3, 3, 3),
}


class LaksNetAblation(nn.Module):
    def __init__(self, kernels: tuple[int, ...], dropout: float = 0.5):
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 3
        for i, k in enumerate(kernels):
            out_ch = WIDTHS[i] if i < len(WIDTHS) else WIDTHS[-1]
            layers += [nn.Conv2d(in_ch, out_ch, k, padding=k // 2), nn.ReLU(inplace=True)]
            if i < POOLED_LAYERS:
                layers.append(nn.MaxPool2d(2))
            in_ch = out_ch
        layers += [nn.AdaptiveAvgPool2d((1, 576 // in_ch)), nn.Dropout(dropout)]
        self.kernels = tuple(kernels)
        self.features = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(576, 256), nn.ReLU(inplace=True),
                                  nn.Dropout(dropout), nn.Linear(256, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


def _register(name: str, kernels: tuple[int, ...]) -> None:
    desc = f"LaksNet ablation (Table 4): {len(kernels)} conv layers, kernels {'/'.join(map(str, kernels))}"

    @register_model(name, LAKSNET_PREPROCESS, desc)
    def factory(dropout: float = 0.5) -> nn.Module:
        return LaksNetAblation(kernels, dropout=dropout)

    factory.__name__ = name


for _name, _kernels in ABLATIONS.items():
    _register(_name, _kernels)
