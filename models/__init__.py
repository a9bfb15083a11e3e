"""Models of the LaksNet paper, their preprocessing, training and evaluation.

Importing the package imports nothing heavy: the car and frame facts (models.core.vehicle) stay free of
torch and cv2, so the drive server's wire path (drive_server.protocol, stats, controller) loads
neither. The names below are resolved on first use (PEP 562), and each architecture module is
imported when a model of it is first created or listed (models.core.registry, timm-style).
"""
from __future__ import annotations

import importlib

_LAZY = {
    "PreprocessSpec": "models.core.preprocess",
    "decode_jpeg": "models.core.preprocess",
    "crop_resize": "models.core.preprocess",
    "to_input_tensor": "models.core.preprocess",
    "create_model": "models.core.registry",
    "list_models": "models.core.registry",
    "get_preprocess": "models.core.registry",
    "register_model": "models.core.registry",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'models' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
