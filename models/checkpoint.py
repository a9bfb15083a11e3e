"""Checkpoints are plain dicts of tensors and plain values: torch.load(weights_only=True) reads
them, so loading a checkpoint never runs code."""
from __future__ import annotations

import pickle
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn

from models.preprocess import PreprocessSpec
from models.registry import create_model

CHECKPOINT_FORMAT = "laksnet-drive-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """The file is missing, unreadable, unsafe or not a checkpoint of this project."""


@dataclass
class LoadedCheckpoint:
    model: nn.Module          # in eval mode, on the requested device
    arch: str
    arch_args: dict
    preprocess: PreprocessSpec
    provenance: dict
    path: Path


def plain_data(value, where: str = "provenance"):
    """Copy `value` as plain JSON-like data (dict/list/str/int/float/bool/None).

    weights_only=True refuses anything else when loading, even a str subclass such as
    torch.__version__, so a checkpoint that holds one could be written but never read back.
    Paths, tuples and numpy scalars are converted; other objects raise TypeError here.
    """
    if value is None or type(value) in (bool, int, float, str):
        return value
    if isinstance(value, (str, Path)):
        return str(value)
    if isinstance(value, bool):
        return bool(value)
    if isinstance(value, dict):
        return {str(k): plain_data(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_data(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "item") and getattr(value, "ndim", None) == 0:   # numpy / torch scalars
        return plain_data(value.item(), where)
    if isinstance(value, (int, float)):
        return float(value) if isinstance(value, float) else int(value)
    raise TypeError(f"{where}: {type(value).__name__} cannot be stored in a checkpoint (plain data only)")


def save_checkpoint(path: str | Path, model: nn.Module, arch: str, arch_args: dict,
                    preprocess: PreprocessSpec, provenance: dict) -> Path:
    """Write a checkpoint atomically (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "arch": arch,
        "arch_args": plain_data(dict(arch_args), "arch_args"),
        "state_dict": state,
        "preprocess": preprocess.to_dict(),
        "provenance": plain_data(provenance),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_checkpoint_dict(path: str | Path) -> dict:
    """Load and validate the raw checkpoint dict (weights_only=True: data, never code)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):
        # torch.save writes a zip archive; anything else (junk, a legacy pickle) is refused
        # before torch.load sees it.
        raise CheckpointError(f"{path} is not a readable checkpoint (not a torch.save zip archive)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"{path} is not a safe checkpoint (it would need to run code to load; refused): "
            f"{str(exc).splitlines()[0]}") from None
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, struct.error) as exc:
        raise CheckpointError(f"{path} is not a readable checkpoint: {str(exc).splitlines()[0]}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a {CHECKPOINT_FORMAT} file")
    if payload.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has format version {payload.get('format_version')}, "
                              f"this program reads version {CHECKPOINT_VERSION}")
    for key in ("arch", "arch_args", "state_dict", "preprocess", "provenance"):
        if key not in payload:
            raise CheckpointError(f"{path} lacks the {key!r} entry")
    return payload


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> LoadedCheckpoint:
    """Load a checkpoint into its architecture, in eval mode. Raises CheckpointError."""
    payload = read_checkpoint_dict(path)
    try:
        preprocess = PreprocessSpec.from_dict(payload["preprocess"])
        model = create_model(payload["arch"], **payload["arch_args"])
        model.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: cannot build its model: {str(exc).splitlines()[0]}") from None
    model.to(device).eval()
    return LoadedCheckpoint(model=model, arch=payload["arch"], arch_args=payload["arch_args"],
                            preprocess=preprocess, provenance=payload["provenance"], path=Path(path))
