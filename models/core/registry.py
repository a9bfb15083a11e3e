"""Model registry: architectures are registered by name with their preprocessing.

As in timm, each architecture module registers its models with @register_model when it is
imported; the registry imports a module only when one of its models is first asked for
(`ARCH_MODULES` maps the names to their modules), so importing `models` costs nothing.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    import torch.nn as nn

    from models.core.preprocess import PreprocessSpec

# Every module that registers architectures, with the names it registers (a name's module is
# imported on first use; list_models imports them all). tests/test_models_registry.py checks that
# this table and the registrations agree.
ARCH_MODULES: dict[str, tuple[str, ...]] = {
    "models.core.laksnet": ("laksnet",),
    "models.core.nvidia": ("nvidia",),
    "models.core.ablations": ("ablation_7conv_3x3", "ablation_5conv_5x5", "ablation_5conv_3x7x7_2x5x5",
                         "ablation_3conv_7x7", "ablation_3conv_3x3"),
    "models.core.backbones": ("alexnet", "googlenet", "mobilenet_v2", "resnet50", "resnext50", "resnet101",
                         "squeezenet", "densenet201", "xception", "nasnetlarge"),
}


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


def _import_all() -> None:
    for module in ARCH_MODULES:
        importlib.import_module(module)


def _entry(name: str) -> ModelEntry:
    if name not in _REGISTRY:
        module = next((m for m, names in ARCH_MODULES.items() if name in names), None)
        if module is not None:
            importlib.import_module(module)
        else:
            _import_all()         # an unknown name: the error below lists every known one
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(sorted(_REGISTRY))}") from None


def create_model(name: str, **arch_args) -> nn.Module:
    """Build a registered architecture. Output: (N, 1) steering for (N, 3, h, w) input."""
    return _entry(name).factory(**arch_args)


def list_models() -> list[str]:
    _import_all()
    return sorted(_REGISTRY)


def get_preprocess(name: str) -> PreprocessSpec:
    """The preprocessing a registered architecture expects."""
    return _entry(name).preprocess
