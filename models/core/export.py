"""Export a checkpoint to ONNX, with its preprocessing spec in the ONNX metadata.

    python -m models.export checkpoints/laksnet.pt --onnx laksnet.onnx

The drive server builds the same graph in memory (export_onnx_bytes) for its ONNX Runtime path.
torch 2.14's default exporter (dynamo=True) uses torch.export + onnxscript; the legacy
TorchScript exporter (dynamo=False) still works but is deprecated and warns, so it is only the
fallback. Opset 18 runs on onnxruntime >= 1.14.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import logging
import sys
import warnings
from pathlib import Path

import torch
import torch.nn as nn

from models.core.checkpoint import CheckpointError, LoadedCheckpoint, load_checkpoint
from models.core.preprocess import PreprocessSpec

log = logging.getLogger(__name__)

ONNX_OPSET = 18
INPUT_NAME = "image"        # (1, 3, h, w) float32, normalized as the spec says
UINT8_INPUT_NAME = "model_image"   # (1, h, w, 3) uint8 from crop_resize (add_uint8_input)
OUTPUT_NAME = "steering"    # (1, 1) float32
METADATA_PREPROCESS = "laksnet.preprocess"   # PreprocessSpec.to_dict() as JSON
METADATA_ARCH = "laksnet.arch"
METADATA_ARCH_ARGS = "laksnet.arch_args"


class ExportError(RuntimeError):
    """The model could not be exported to ONNX."""


def export_onnx_bytes(model: nn.Module, spec: PreprocessSpec, arch: str = "",
                      arch_args: dict | None = None, batch_size: int = 1) -> bytes:
    """Serialized ONNX model (fixed batch) of `model` in eval mode, metadata included.

    Exports a copy on the CPU: the caller's model keeps its device and train/eval mode.
    """
    import onnx

    model = copy.deepcopy(model).to("cpu").eval()
    h, w = spec.input_hw
    example = torch.zeros(batch_size, 3, h, w, dtype=torch.float32)
    errors = []
    proto = None
    quiet = [logging.getLogger(n) for n in ("onnx_ir", "onnxscript", "torch.onnx")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.WARNING)
    for dynamo in (True, False):
        try:
            with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
                warnings.simplefilter("ignore")
                if dynamo:
                    program = torch.onnx.export(model, (example,), dynamo=True, verbose=False,
                                                input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                                                opset_version=ONNX_OPSET, optimize=True)
                    proto = program.model_proto
                else:
                    buf = io.BytesIO()
                    torch.onnx.export(model, (example,), buf, dynamo=False,
                                      input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                                      opset_version=ONNX_OPSET)
                    proto = onnx.load_from_string(buf.getvalue())
            break
        except Exception as exc:  # noqa: BLE001 - exporter failures have many types; try the other one
            errors.append(f"dynamo={dynamo}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
            log.debug("ONNX export with dynamo=%s failed", dynamo, exc_info=True)
    for q, level in zip(quiet, levels):
        q.setLevel(level)
    if proto is None:
        raise ExportError("ONNX export failed: " + "; ".join(errors))
    meta = {METADATA_PREPROCESS: json.dumps(spec.to_dict()), METADATA_ARCH: arch,
            METADATA_ARCH_ARGS: json.dumps(arch_args or {})}
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    return proto.SerializeToString()


def add_uint8_input(onnx_bytes: bytes, spec: PreprocessSpec) -> bytes:
    """The same model taking the uint8 model image instead of the normalized tensor.

    Input UINT8_INPUT_NAME: uint8 (1, h, w, 3), what models.core.preprocess.crop_resize returns (the
    crop, resized, in the spec's color space). The graph casts it to float, moves the channels
    first and normalizes with the spec's mean and std, as models.core.preprocess.to_input_tensor does
    (same operations, same order: the model sees the same input), then runs the model. So the
    per-frame path needs no torch and no float copy of the image outside ONNX Runtime.
    """
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    proto = onnx.load_from_string(onnx_bytes)
    graph = proto.graph
    h, w = spec.input_hw
    old_inputs = [i for i in graph.input if i.name == INPUT_NAME]
    if len(old_inputs) != 1:
        raise ExportError(f"the exported graph has no input named {INPUT_NAME!r}")
    graph.input.remove(old_inputs[0])
    graph.input.insert(0, helper.make_tensor_value_info(UINT8_INPUT_NAME, TensorProto.UINT8, [1, h, w, 3]))
    graph.initializer.extend([
        numpy_helper.from_array(np.asarray(spec.mean, np.float32).reshape(1, 3, 1, 1), "preprocess_mean"),
        numpy_helper.from_array(np.asarray(spec.std, np.float32).reshape(1, 3, 1, 1), "preprocess_std"),
    ])
    nodes = [
        helper.make_node("Cast", [UINT8_INPUT_NAME], ["preprocess_float"], to=TensorProto.FLOAT),
        helper.make_node("Transpose", ["preprocess_float"], ["preprocess_nchw"], perm=[0, 3, 1, 2]),
        helper.make_node("Sub", ["preprocess_nchw", "preprocess_mean"], ["preprocess_centered"]),
        helper.make_node("Div", ["preprocess_centered", "preprocess_std"], [INPUT_NAME]),
    ]
    for i, node in enumerate(nodes):
        graph.node.insert(i, node)
    onnx.checker.check_model(proto)
    return proto.SerializeToString()


def export_checkpoint(ckpt: LoadedCheckpoint) -> bytes:
    return export_onnx_bytes(ckpt.model, ckpt.preprocess, ckpt.arch, ckpt.arch_args)


def read_onnx_preprocess(onnx_bytes_or_path: bytes | str | Path) -> PreprocessSpec:
    """The PreprocessSpec stored in an exported model's metadata."""
    import onnx

    if isinstance(onnx_bytes_or_path, (str, Path)):
        proto = onnx.load(str(onnx_bytes_or_path))
    else:
        proto = onnx.load_from_string(onnx_bytes_or_path)
    meta = {p.key: p.value for p in proto.metadata_props}
    if METADATA_PREPROCESS not in meta:
        raise ValueError("this ONNX model has no preprocessing metadata")
    return PreprocessSpec.from_dict(json.loads(meta[METADATA_PREPROCESS]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.export", description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a checkpoint written by models.training.train")
    parser.add_argument("--onnx", required=True, metavar="OUT.onnx", help="where to write the ONNX model")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        ckpt = load_checkpoint(args.checkpoint, device="cpu")
        data = export_checkpoint(ckpt)
    except (CheckpointError, ExportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - e.g. struct.error from torch.load on a junk file
        print(f"error: {args.checkpoint} is not a readable checkpoint: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.onnx)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(out)
    print(f"wrote {out} ({len(data)} bytes, arch {ckpt.arch}, input {ckpt.preprocess.input_hw}, opset {ONNX_OPSET})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
