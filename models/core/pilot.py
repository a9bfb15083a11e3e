"""The pilot: checkpoint -> steering for one camera frame.

Preprocessing is the checkpoint's own PreprocessSpec applied by models.core.preprocess (the same
functions training uses); the pilot has no crop, resize or color order of its own.
Two runtimes give the same steering (tests check it): plain torch, and ONNX Runtime on a graph
exported in memory from the checkpoint (models.core.export), which is several times faster on a CPU;
its per-frame path decodes straight to what the crop needs and feeds the uint8 model image,
in a buffer reused for every frame, to a graph that does the normalization itself.
"""
from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from models.core.checkpoint import CheckpointError, load_checkpoint
from models.core.preprocess import (FrameToModelImage, PreprocessSpec, check_jpeg_header, crop_resize, decode_jpeg,
                               to_input_tensor)
from models.core.vehicle import FRAME_HEIGHT, FRAME_WIDTH, clamp_steering

log = logging.getLogger(__name__)

RUNTIMES = ("auto", "torch", "onnx")


class PilotError(RuntimeError):
    """The pilot cannot be built (runtime or device not available)."""


@dataclass
class Prediction:
    steering: float          # clamped to [-1, 1]
    raw_steering: float      # model output before clamping
    decode_ms: float
    preprocess_ms: float
    inference_ms: float


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise PilotError(f"--device {device}: CUDA is not available on this machine")
    if not (device == "cpu" or device.startswith("cuda")):
        raise PilotError(f"unknown device {device!r} (use auto, cpu, cuda, cuda:N)")
    return device


def default_threads() -> int:
    """1 thread on machines with <= 2 cores (the simulator needs a core too; two inference
    threads on a busy 2-core machine raised p99 several-fold here), else 2."""
    return 1 if (os.cpu_count() or 1) <= 2 else 2


class Pilot:
    """Load a checkpoint and predict steering from JPEG bytes or RGB frames.

    runtime: 'onnx' (ONNX Runtime on a graph exported at start-up; the per-frame path then has
    no torch at all: the uint8 model image goes into the graph, which normalizes it), 'torch',
    or 'auto' (ONNX on CPU, torch on CUDA). threads: the runtime's inference threads (default
    default_threads()). ONNX Runtime takes them per session; torch only has a process-wide
    setting, so the torch runtime on CPU calls torch.set_num_threads(threads). Nothing else in
    the process is changed.
    """

    def __init__(self, checkpoint: str | Path, device: str = "auto", runtime: str = "auto",
                 threads: int | None = None):
        if runtime not in RUNTIMES:
            raise PilotError(f"unknown runtime {runtime!r} (use {', '.join(RUNTIMES)})")
        self.device = resolve_device(device)
        self.threads = threads or default_threads()
        self.checkpoint = load_checkpoint_clearly(checkpoint, self.device)
        self.spec: PreprocessSpec = self.checkpoint.preprocess
        self.arch = self.checkpoint.arch
        self.model = self.checkpoint.model
        check_drives(self.checkpoint, self._torch_steering)    # before any export: one clear line
        self._onnx_float = None          # the exported graph with the normalized float input
        self._session = None             # ONNX Runtime session of the uint8-input graph
        self._float_session = None       # made on first use of infer() with the ONNX runtime
        self._frames = FrameToModelImage(self.spec)
        if runtime == "onnx" or (runtime == "auto" and self.device == "cpu"):
            try:
                self._build_onnx()
            except Exception as exc:  # noqa: BLE001 - any exporter/runtime failure
                if runtime == "onnx":
                    raise PilotError(f"ONNX runtime unavailable: {exc}") from exc
                log.warning("ONNX Runtime path unavailable (%s); using torch", exc)
        self.runtime = "onnx" if self._session is not None else "torch"
        if self.runtime == "torch" and self.device == "cpu":
            torch.set_num_threads(self.threads)
            self.model = self.model.to(memory_format=torch.channels_last)
        self.warm_up()
        check_drives(self.checkpoint, self.predict_frame)      # the runtime that will drive
        log.info("pilot: %s from %s, runtime %s on %s, %d thread(s), input %s", self.arch,
                 self.checkpoint.path, self.runtime, self.device, self.threads, self.spec.input_hw)

    def _new_session(self, onnx_bytes: bytes):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        providers = ["CPUExecutionProvider"]
        if self.device.startswith("cuda") and "CUDAExecutionProvider" in ort.get_available_providers():
            providers.insert(0, "CUDAExecutionProvider")
        return ort.InferenceSession(onnx_bytes, sess_options=opts, providers=providers)

    def _build_onnx(self) -> None:
        from models.core.export import OUTPUT_NAME, UINT8_INPUT_NAME, add_uint8_input, export_checkpoint

        started = time.perf_counter()
        self._onnx_float = export_checkpoint(self.checkpoint)
        self._session = self._new_session(add_uint8_input(self._onnx_float, self.spec))
        # Bound once: the session reads the reused image buffer and writes the reused output.
        import onnxruntime as ort
        self._output = np.zeros((1, 1), np.float32)
        self._binding = self._session.io_binding()
        self._binding.bind_cpu_input(UINT8_INPUT_NAME, self._frames.batch)
        self._binding.bind_ortvalue_output(OUTPUT_NAME, ort.OrtValue.ortvalue_from_numpy(self._output))
        log.debug("ONNX export + session in %.2f s", time.perf_counter() - started)

    def _torch_steering(self, rgb: np.ndarray) -> float:
        """Plain torch on the checkpoint's model, before any runtime is built (start-up check)."""
        t = to_input_tensor(crop_resize(rgb, self.spec)[None], self.spec).to(self.device)
        with torch.inference_mode():
            return float(self.model(t).reshape(-1)[0])

    def warm_up(self, iterations: int = 3) -> None:
        h, w = self.spec.input_hw
        for _ in range(iterations):
            self._infer_model_image(np.zeros((1, h, w, 3), np.uint8))

    def infer(self, x: np.ndarray | torch.Tensor) -> float:
        """Raw model output for one normalized (1, 3, h, w) input (to_input_tensor's output)."""
        if self._session is not None:
            if self._float_session is None:
                self._float_session = self._new_session(self._onnx_float)
            arr = x.numpy() if isinstance(x, torch.Tensor) else x
            name = self._float_session.get_inputs()[0].name
            out = self._float_session.run(None, {name: np.ascontiguousarray(arr, dtype=np.float32)})[0]
            return float(out.reshape(-1)[0])
        t = torch.as_tensor(x).to(self.device)
        if self.device == "cpu":
            t = t.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            return float(self.model(t).reshape(-1)[0])

    def _infer_model_image(self, image: np.ndarray) -> float:
        """Raw model output for uint8 (1, h, w, 3) model images (crop_resize's output)."""
        if self._session is None:
            return self.infer(to_input_tensor(image, self.spec))
        if image is not self._frames.batch:
            self._frames.batch[...] = image
        self._session.run_with_iobinding(self._binding)
        return float(self._output[0, 0])

    def predict_frame(self, rgb: np.ndarray) -> float:
        """Clamped steering for one decoded 160x320x3 uint8 RGB camera frame: the same
        preprocessing and inference as predict_jpeg, after the decode (models.evaluation.closedloop feeds
        it synthesized views)."""
        raw = self._infer_model_image(crop_resize(rgb, self.spec)[None])
        if not math.isfinite(raw):
            raise FloatingPointError(f"model output is not finite: {raw!r}")
        return clamp_steering(raw)

    def predict_jpeg(self, jpeg: bytes) -> Prediction:
        """Decode, preprocess and predict one frame, with the time of each stage.

        Raises models.core.preprocess.ImageDecodeError for bytes that are not a 320x160 JPEG; the
        header is checked before anything is decoded (check_jpeg_header).
        """
        t0 = time.perf_counter()
        check_jpeg_header(jpeg)
        if self._session is not None:      # decode to BGR, crop, resize, convert the small image
            bgr = self._frames.decode(jpeg)
            t1 = time.perf_counter()
            image = self._frames.fill(bgr)
            t2 = time.perf_counter()
            raw = self._infer_model_image(image)
        else:
            rgb = decode_jpeg(jpeg)
            t1 = time.perf_counter()
            x = to_input_tensor(crop_resize(rgb, self.spec), self.spec)
            t2 = time.perf_counter()
            raw = self.infer(x)
        t3 = time.perf_counter()
        if not math.isfinite(raw):
            raise FloatingPointError(f"model output is not finite: {raw!r}")
        return Prediction(steering=clamp_steering(raw), raw_steering=raw, decode_ms=(t1 - t0) * 1e3,
                          preprocess_ms=(t2 - t1) * 1e3, inference_ms=(t3 - t2) * 1e3)


def check_frame_like_the_simulator() -> np.ndarray:
    """A deterministic 160x320 RGB frame that looks like a simulator's: sky, a grey road
    between grass verges, texture (the start-up check feeds it to the model)."""
    rng = np.random.default_rng(0)
    frame = np.empty((FRAME_HEIGHT, FRAME_WIDTH, 3), np.float32)
    frame[:70] = (150, 180, 220)                              # sky
    frame[70:] = (90, 120, 60)                                # grass
    rows = np.arange(70, FRAME_HEIGHT)[:, None]
    half = 20 + (rows - 70) * 1.6                             # the road widens towards the car
    cols = np.arange(FRAME_WIDTH)[None, :]
    road = np.abs(cols - FRAME_WIDTH // 2) < half
    frame[70:][road] = (110, 110, 112)
    frame += rng.normal(0, 6, frame.shape)
    return np.clip(frame, 0, 255).astype(np.uint8)


#: The start-up check's bound on the raw (unclamped) steering: a trained model gives about
#: [-1.5, 1.5]; a broken normalization (a mean of 1e30) gives 1e25, finite but always full lock.
MAX_CHECK_RAW_STEERING = 10.0


def check_drives(checkpoint, steer) -> None:
    """Raise CheckpointError (one line) unless steer(frame) gives a finite steering for a
    frame that looks like the simulator's: a checkpoint that loads but cannot drive (NaN
    weights, a preprocessing that breaks the model) is refused at start-up, not on every frame."""
    try:
        value = steer(check_frame_like_the_simulator())
    except FloatingPointError as exc:
        raise CheckpointError(f"{checkpoint.path}: the model cannot steer: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a model that raises on a real frame cannot drive
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise CheckpointError(f"{checkpoint.path}: the model fails on a simulator frame: "
                              f"{type(exc).__name__}: {first[:200]}") from None
    if not math.isfinite(value):
        raise CheckpointError(f"{checkpoint.path}: the model's steering for a simulator frame is {value!r}, "
                              "not a finite number; it cannot drive")
    if abs(value) > MAX_CHECK_RAW_STEERING:
        raise CheckpointError(f"{checkpoint.path}: the model's raw steering for a simulator frame is {value:.3g}, "
                              f"far outside [-1, 1] (limit +-{MAX_CHECK_RAW_STEERING:g}); it would steer at full "
                              "lock on every frame")


def load_checkpoint_clearly(path: str | Path, device: str = "cpu"):
    """models.core.checkpoint.load_checkpoint, with any failure reported as one CheckpointError
    (torch.load raises struct.error, for instance, on a tiny junk file)."""
    try:
        return load_checkpoint(path, device=device)
    except CheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever torch.load trips on, it is not a checkpoint
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"{path} is not a readable checkpoint: {first}") from None
