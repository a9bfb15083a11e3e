"""The NVIDIA end-to-end model as in the paper's comparison (559,419 parameters, 70x320 crop)."""
from __future__ import annotations

import torch
import torch.nn as nn

from models.core.preprocess import ROAD_CROP_ROWS, PreprocessSpec
from models.core.registry import register_model

NVIDIA_PREPROCESS = PreprocessSpec(*ROAD_CROP_ROWS, color_space="rgb")


class NvidiaModel(nn.Module):
    def __init__(self, dropout: float = 0.5):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 24, 5, stride=2), nn.ELU(),
            nn.Conv2d(24, 36, 5, stride=2), nn.ELU(),
            nn.Conv2d(36, 48, 5, stride=2), nn.ELU(),
            nn.Conv2d(48, 64, 3), nn.ELU(),
            nn.Conv2d(64, 64, 3), nn.ELU(),
            nn.Dropout(dropout),
        )
        self.head = nn.Sequential(
            nn.Flatten(), nn.Linear(4224, 100), nn.ELU(), nn.Linear(100, 50), nn.ELU(),
            nn.Linear(50, 10), nn.ELU(), nn.Linear(10, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


@register_model("nvidia", NVIDIA_PREPROCESS, "NVIDIA PilotNet variant, 559,419 parameters, 70x320 RGB crop")
def nvidia(dropout: float = 0.5) -> nn.Module:
    return NvidiaModel(dropout=dropout)
