"""Checkpoints are plain dicts of tensors and plain values: torch.load(weights_only=True) reads
them, so loading a checkpoint never runs code."""
from __future__ import annotations

import math
import pickle
import re
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn

from models.core.preprocess import PreprocessSpec
from models.core.registry import create_model

CHECKPOINT_FORMAT = "laksnet-drive-checkpoint"
CHECKPOINT_VERSION = 1
#: The most a checkpoint may hold once loaded (the sum of its zip entries' sizes), checked in the
#: zip directory before torch.load: the shipped ones hold 1-2 MB, the largest backbone (VGG19)
#: ~550 MB. torch.save writes stored (uncompressed) entries only; torch.load would inflate
#: deflated ones, so a 5 MB file could make it allocate 4 GiB.
MAX_CHECKPOINT_BYTES = 1 << 30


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


def check_zip_entries(path: Path, max_bytes: int | None = None) -> None:
    """Refuse, from the zip directory alone (nothing is inflated), a checkpoint with compressed
    entries (torch.save never writes them) or whose entries add up to more than max_bytes
    (default MAX_CHECKPOINT_BYTES)."""
    max_bytes = MAX_CHECKPOINT_BYTES if max_bytes is None else max_bytes
    try:
        with zipfile.ZipFile(path) as archive:
            entries = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise CheckpointError(f"{path} is not a readable checkpoint: {_first_line(exc)}") from None
    compressed = [e.filename for e in entries if e.compress_type != zipfile.ZIP_STORED]
    if compressed:
        raise CheckpointError(f"{path}: compressed zip entries ({_shown(compressed, 3)}); torch.save writes "
                              "none, and inflating them could take any amount of memory: refused")
    total = sum(e.file_size for e in entries)
    if total > max_bytes:
        raise CheckpointError(f"{path}: its entries hold {total / 2**20:.0f} MiB, above the limit of "
                              f"{max_bytes / 2**20:.0f} MiB for a checkpoint: refused before loading")


def _tensors_in(value, where: str) -> list[str]:
    """Where in plain data (dicts, lists) a tensor hides."""
    if isinstance(value, torch.Tensor):
        return [where]
    if isinstance(value, dict):
        return [w for k, v in value.items() for w in _tensors_in(v, f"{where}.{k}")]
    if isinstance(value, (list, tuple)):
        return [w for i, v in enumerate(value) for w in _tensors_in(v, f"{where}[{i}]")]
    return []


_ANSI_RE = re.compile(r"\x1b\[[0-9;?]*[ -/]*[@-~]")


def _first_line(exc: BaseException) -> str:
    """The first line of a library's message, without terminal colour codes (torch bolds parts)."""
    lines = str(exc).splitlines()
    return _ANSI_RE.sub("", lines[0] if lines else type(exc).__name__).strip()


def load_data_only(path: str | Path):
    """torch.load a torch.save file as data only (weights_only=True, after the zip checks of
    check_zip_entries): a file that would run code, or inflate without bound, is refused with one
    CheckpointError line. Every checkpoint kind of the project (steering models, RoadNet) loads here."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):
        # torch.save writes a zip archive; anything else (junk, a legacy pickle) is refused
        # before torch.load sees it.
        raise CheckpointError(f"{path} is not a readable checkpoint (not a torch.save zip archive)")
    check_zip_entries(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"{path} is not a safe checkpoint (it would need to run code to load; refused): "
            f"{_first_line(exc)}") from None
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, struct.error) as exc:
        raise CheckpointError(f"{path} is not a readable checkpoint: {str(exc).splitlines()[0]}") from None
    return payload


def read_checkpoint_dict(path: str | Path) -> dict:
    """Load (load_data_only) and validate the raw checkpoint dict of a steering model."""
    path = Path(path)
    payload = load_data_only(path)
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a {CHECKPOINT_FORMAT} file")
    if payload.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has format version {payload.get('format_version')}, "
                              f"this program reads version {CHECKPOINT_VERSION}")
    for key in ("arch", "arch_args", "state_dict", "preprocess", "provenance"):
        if key not in payload:
            raise CheckpointError(f"{path} lacks the {key!r} entry")
    hidden = [w for key in ("arch_args", "preprocess", "provenance") for w in _tensors_in(payload[key], key)]
    if hidden:      # plain data only: weights belong in state_dict, where their shapes are checked
        raise CheckpointError(f"{path}: tensors outside state_dict ({_shown(hidden, 3)}); refused")
    return payload


#: arch_args whose name says it points somewhere (weights_path, ...): a checkpoint carries its
#: weights itself, and loading one never opens another file.
_NAMES_A_FILE = ("path", "file", "url", "dir", "uri")


def _shown(keys, n: int = 5) -> str:
    keys = list(keys)
    more = f" (+{len(keys) - n} more)" if len(keys) > n else ""
    return ", ".join(repr(k) for k in keys[:n]) + more


def check_arch_args(path, arch_args) -> None:
    """Refuse arch_args that are not a dict of plain values, or that name a file to open."""
    if not isinstance(arch_args, dict):
        raise CheckpointError(f"{path}: arch_args is {type(arch_args).__name__}, expected a dict")
    for key, value in arch_args.items():
        if any(word in str(key).lower() for word in _NAMES_A_FILE):
            raise CheckpointError(f"{path}: arch_args names a file to open ({key!r}); refused: a checkpoint "
                                  "holds its weights itself")
        if not (value is None or type(value) in (bool, int, float)):
            raise CheckpointError(f"{path}: arch_args {key!r} is {type(value).__name__}; only numbers and "
                                  "booleans are accepted")


def check_state_dict(path, model: nn.Module, state) -> None:
    """Raise CheckpointError naming the keys and shapes that do not fit the model, or the
    tensors that hold NaN or infinite values."""
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: state_dict is {type(state).__name__}, expected a dict of tensors")
    not_tensors = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if not_tensors:
        raise CheckpointError(f"{path}: state_dict entries that are not tensors: {_shown(not_tensors)}")
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [f"{k} {tuple(state[k].shape)} (model {tuple(v.shape)})" for k, v in expected.items()
              if k in state and tuple(state[k].shape) != tuple(v.shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {_shown(missing)}")
        if unexpected:
            parts.append(f"unexpected {_shown(unexpected)}")
        if shapes:
            parts.append(f"wrong shape {_shown(shapes)}".replace("'", ""))
        raise CheckpointError(f"{path}: its weights do not fit a {type(model).__name__}: " + "; ".join(parts))
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"{path}: weights that are NaN or infinite in {_shown(bad)}; this checkpoint "
                              "cannot steer")


def check_preprocess(path, spec: PreprocessSpec) -> None:
    """A spec the model can be fed with: finite mean, std >= 1e-3 (pixel units), an input of at
    least 8x8 pixels."""
    values = list(spec.mean) + list(spec.std)
    if len(spec.mean) != 3 or len(spec.std) != 3 or not all(math.isfinite(v) for v in values):
        raise CheckpointError(f"{path}: preprocessing mean/std must be 3 finite numbers each")
    if min(spec.std) < 1e-3:
        raise CheckpointError(f"{path}: preprocessing std {list(spec.std)} has a value below 1e-3 "
                              "(it would divide by ~0)")
    h, w = spec.input_hw
    if h < 8 or w < 8:
        raise CheckpointError(f"{path}: preprocessing gives a {h}x{w} model input (at least 8x8 needed)")


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> LoadedCheckpoint:
    """Load a checkpoint into its architecture, in eval mode. Raises CheckpointError, which names
    what is wrong: keys or shapes that do not fit, NaN weights, a preprocessing that cannot
    work, arch_args that name a file (never opened)."""
    payload = read_checkpoint_dict(path)
    check_arch_args(path, payload["arch_args"])
    try:
        preprocess = PreprocessSpec.from_dict(payload["preprocess"])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{path}: bad preprocessing spec: {str(exc).splitlines()[0]}") from None
    check_preprocess(path, preprocess)
    try:
        model = create_model(payload["arch"], **payload["arch_args"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: cannot build its model: {str(exc).splitlines()[0]}") from None
    check_state_dict(path, model, payload["state_dict"])
    try:
        model.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: cannot load its weights: {str(exc).splitlines()[0]}") from None
    model.to(device).eval()
    return LoadedCheckpoint(model=model, arch=payload["arch"], arch_args=payload["arch_args"],
                            preprocess=preprocess, provenance=payload["provenance"], path=Path(path))
