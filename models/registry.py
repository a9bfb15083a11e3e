"""Model registry: architectures are registered by name with their preprocessing.

As in timm, the registry knows nothing of the model modules: each module registers its
architectures with @register_model when it is imported, and models/__init__.py imports them all.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch.nn as nn

from models.preprocess import PreprocessSpec


@dataclass(frozen=True)
class ModelEntry:
    name: str
    factory: Callable[..., nn.Module]
    preprocess: PreprocessSpec
    description: str


_REGISTRY: dict[str, ModelEntry] = {}


def register_model(name: str, preprocess: PreprocessSpec, description: str = ""):
    """Decorator: register `factory(**arch_args) -> nn.Module` under `name`."""
    def wrap(factory: Callable[..., nn.Module]):
        if name in _REGISTRY:
            raise ValueError(f"model {name!r} registered twice")
        _REGISTRY[name] = ModelEntry(name, factory, preprocess, description or (factory.__doc__ or "").strip())
        return factory
    return wrap


def _entry(name: str) -> ModelEntry:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(sorted(_REGISTRY))}") from None


def create_model(name: str, **arch_args) -> nn.Module:
    """Build a registered architecture. Output: (N, 1) steering for (N, 3, h, w) input."""
    return _entry(name).factory(**arch_args)


def list_models() -> list[str]:
    return sorted(_REGISTRY)


def get_preprocess(name: str) -> PreprocessSpec:
    """The preprocessing a registered architecture expects."""
    return _entry(name).preprocess
