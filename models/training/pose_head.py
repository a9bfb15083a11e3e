"""An auxiliary pose head for training only (`models.train --aux-pose-weight W`).

The steering model's last Linear layer reads a feature vector; a second Linear layer on that same
vector predicts the image's pose relative to the road centre (lateral offset, heading), which the
road truth and the synthesized views label exactly (models.training.augment.augment_with_pose).
The loss adds W x the pose error (each component divided by POSE_SCALE, so a metre and a tenth of
a radian weigh the same) over the samples whose pose is known. The idea, from issue 16: a model
that must say where it is on the road learns features that read the pose, and steers back with
more of the feedback its labels teach.

The head is not part of the checkpoint: the drive server and every evaluation load the steering
model exactly as before. The training state file keeps it (`pose_head`), so a resumed run goes on
with the same head.
"""
from __future__ import annotations

import torch
import torch.nn as nn

POSE_SCALE = (1.0, 0.1)    # metres, radians: the pose loss's unit of each component


def last_linear(model: nn.Module) -> nn.Linear:
    """The model's output layer: the last nn.Linear in module order."""
    linears = [m for m in model.modules() if isinstance(m, nn.Linear)]
    if not linears:
        raise ValueError(f"--aux-pose-weight needs a model whose output layer is an nn.Linear; "
                         f"{type(model).__name__} has none")
    return linears[-1]


class PoseAuxNet(nn.Module):
    """model(x) -> (steering (N, 1), pose in POSE_SCALE units (N, 2)); `model` stays the same module,
    so its state_dict and checkpoint are unchanged."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        out_layer = last_linear(model)
        self.pose_head = nn.Linear(out_layer.in_features, 2)
        self._features: torch.Tensor | None = None
        self._active = False
        out_layer.register_forward_pre_hook(self._keep_features)

    def _keep_features(self, _module: nn.Module, args: tuple) -> None:
        if self._active:
            self._features = args[0]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._active = True
        try:
            steering = self.model(x)
            features = self._features
        finally:
            self._active, self._features = False, None
        return steering, self.pose_head(features)


def pose_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared pose error (POSE_SCALE units) over the known components; 0 when none is known."""
    scale = torch.tensor(POSE_SCALE, dtype=target.dtype, device=target.device)
    known = torch.isfinite(target)
    if not bool(known.any()):
        return pred.sum() * 0.0
    err = pred - torch.where(known, target / scale, torch.zeros_like(target))
    return (err[known] ** 2).mean()
