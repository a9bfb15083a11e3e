"""One place for image decoding and model-input preprocessing.

Training (models.training.dataset) and serving (models.core.pilot, used by drive_server and models.evaluation.closedloop) both call these functions, and the
PreprocessSpec travels inside every checkpoint, so the crop, resize, color order and
normalization a model was trained with are exactly the ones it drives with.
"""
from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from models.core.vehicle import FRAME_HEIGHT, FRAME_WIDTH  # noqa: F401  (re-exported: the frame size lives in models.core.vehicle)
#: The road in a 160x320 simulator frame: rows [65, 135), below the horizon and above the hood
#: (LaksNet, NVIDIA and the backbones all crop these rows).
ROAD_CROP_ROWS = (65, 135)
COLOR_SPACES = ("rgb", "yuv")
#: The largest model input side a spec may ask for (the backbones use up to 331): a checkpoint
#: asking for a 20000x20000 resize would need gigabytes per frame before anything can refuse it.
MAX_INPUT_SIDE = 1024


class ImageDecodeError(ValueError):
    """Raised when bytes are not a decodable 320x160 RGB JPEG (or other image)."""


@dataclass(frozen=True)
class PreprocessSpec:
    """How a 160x320 RGB camera frame becomes a model input.

    crop rows [crop_top, crop_bottom) and columns [crop_left, crop_right) of the frame, resize
    the crop to (resize_height, resize_width) with INTER_AREA (None: keep the crop size),
    convert to `color_space`, then input = (pixel - mean) / std per channel.
    """

    crop_top: int = ROAD_CROP_ROWS[0]
    crop_bottom: int = ROAD_CROP_ROWS[1]
    crop_left: int = 0
    crop_right: int = FRAME_WIDTH
    resize_height: int | None = None
    resize_width: int | None = None
    color_space: str = "rgb"
    mean: tuple[float, float, float] = (127.5, 127.5, 127.5)
    std: tuple[float, float, float] = (127.5, 127.5, 127.5)

    def __post_init__(self) -> None:
        if self.color_space not in COLOR_SPACES:
            raise ValueError(f"color_space must be one of {COLOR_SPACES}, got {self.color_space!r}")
        if not (0 <= self.crop_top < self.crop_bottom <= FRAME_HEIGHT):
            raise ValueError(f"bad vertical crop [{self.crop_top}, {self.crop_bottom})")
        if not (0 <= self.crop_left < self.crop_right <= FRAME_WIDTH):
            raise ValueError(f"bad horizontal crop [{self.crop_left}, {self.crop_right})")
        if (self.resize_height is None) != (self.resize_width is None):
            raise ValueError("resize_height and resize_width must both be set or both be None")
        if self.resize_height is not None:
            for name in ("resize_height", "resize_width"):
                value = getattr(self, name)
                if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= MAX_INPUT_SIDE:
                    raise ValueError(f"{name} {value!r}: must be a whole number of pixels in 1..{MAX_INPUT_SIDE}")

    @property
    def input_hw(self) -> tuple[int, int]:
        """(height, width) of the model input."""
        if self.resize_height is not None:
            return (self.resize_height, self.resize_width)
        return (self.crop_bottom - self.crop_top, self.crop_right - self.crop_left)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["mean"] = list(self.mean)
        d["std"] = list(self.std)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PreprocessSpec":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown preprocessing fields: {sorted(unknown)}")
        d = dict(d)
        for key in ("mean", "std"):
            if key in d:
                d[key] = tuple(float(v) for v in d[key])
        return cls(**d)


def decode_jpeg(data: bytes) -> np.ndarray:
    """Decode image bytes (a simulator JPEG) to a HxWx3 uint8 RGB array.

    The decoder of every frame a model sees: recordings read from disk (training, the cache,
    evaluation) and frames received over the socket both go through here (or through
    FrameToModelImage, tested to give the same pixels), so they give identical arrays. Two other
    places call cv2.imdecode themselves: the reports' frame views (drive_server.reporting,
    pictures for people) and the JPEG-artefact augmentation (models.training.augment), which decodes the
    training image it has just re-encoded.
    """
    if not data:
        raise ImageDecodeError("empty image")
    buf = np.frombuffer(data, dtype=np.uint8)
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageDecodeError(f"not a decodable image ({len(data)} bytes)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}   # start of frame (DHT, JPG, DAC excluded)
#: The frame header must come within this many bytes and segments (a simulator frame has it
#: at ~0.2 KB, after 3-4 segments): 700 KB of 0xFF fill bytes or 175,000 empty comments before it
#: used to cost 50-70 ms of Python per frame.
JPEG_HEADER_SEARCH_BYTES = 64 * 1024
JPEG_MAX_HEADER_SEGMENTS = 48
_FILL_RUN = re.compile(rb"\xff+")


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's frame header, read without decoding anything.

    Raises ImageDecodeError when the bytes do not start like a JPEG, when no frame header comes
    before the image data, or when it is not within the first JPEG_HEADER_SEARCH_BYTES bytes and
    JPEG_MAX_HEADER_SEGMENTS segments. Bounded time whatever the bytes: runs of fill bytes are
    skipped by one regular-expression match (C), never byte by byte."""
    if len(data) < 4 or data[0] != 0xFF or data[1] != 0xD8:
        kind = "PNG" if data[:8] == b"\x89PNG\r\n\x1a\n" else "GIF" if data[:4] == b"GIF8" else \
            "BMP" if data[:2] == b"BM" else "WebP" if data[8:12] == b"WEBP" else "not a JPEG"
        raise ImageDecodeError(f"{kind} image: only 320x160 JPEG is accepted ({len(data)} bytes)")
    i, n, segments = 2, len(data), 0
    while i + 4 <= n:
        if i >= JPEG_HEADER_SEARCH_BYTES:
            raise ImageDecodeError(f"JPEG without a frame header in its first {JPEG_HEADER_SEARCH_BYTES // 1024} KiB")
        if data[i] != 0xFF:
            raise ImageDecodeError("corrupt JPEG header (no marker where one belongs)")
        # 0xFF fill bytes may precede any marker: skip the whole run (bounded by the search window)
        i = _FILL_RUN.match(data, i, JPEG_HEADER_SEARCH_BYTES + 2).end() - 1
        if i + 1 >= JPEG_HEADER_SEARCH_BYTES:
            raise ImageDecodeError(f"JPEG without a frame header in its first {JPEG_HEADER_SEARCH_BYTES // 1024} KiB")
        if i + 4 > n:
            break
        marker = data[i + 1]
        segments += 1
        if segments > JPEG_MAX_HEADER_SEGMENTS:
            raise ImageDecodeError(f"JPEG with more than {JPEG_MAX_HEADER_SEGMENTS} segments before its frame header")
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:     # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):
            break                          # end of image / start of scan before any frame header
        length = (data[i + 2] << 8) | data[i + 3]
        if length < 2:
            raise ImageDecodeError("corrupt JPEG header (segment length)")
        if marker in _SOF_MARKERS:
            if i + 9 > n or length < 7:
                break
            height = (data[i + 5] << 8) | data[i + 6]
            width = (data[i + 7] << 8) | data[i + 8]
            return width, height
        i += 2 + length
    raise ImageDecodeError("JPEG without a frame header before its image data")


def check_jpeg_header(data: bytes) -> None:
    """Raise ImageDecodeError unless data is a JPEG whose header says 320x160, before anything
    is decoded: a small file that claims a huge picture (a decompression bomb) costs nothing."""
    if not data:
        raise ImageDecodeError("empty image")
    width, height = jpeg_size(data)
    if (width, height) != (FRAME_WIDTH, FRAME_HEIGHT):
        raise ImageDecodeError(f"JPEG of {width}x{height}, expected {FRAME_WIDTH}x{FRAME_HEIGHT} "
                               "(refused before decoding)")


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file and decode it with decode_jpeg (RGB uint8)."""
    return decode_jpeg(Path(path).read_bytes())


def check_frame(rgb: np.ndarray) -> None:
    """Raise ImageDecodeError unless rgb is a 160x320x3 uint8 frame."""
    if rgb.dtype != np.uint8 or rgb.shape != (FRAME_HEIGHT, FRAME_WIDTH, 3):
        raise ImageDecodeError(
            f"expected a {FRAME_WIDTH}x{FRAME_HEIGHT} RGB frame, got shape {rgb.shape} {rgb.dtype}")


def crop_resize(rgb: np.ndarray, spec: PreprocessSpec) -> np.ndarray:
    """Crop, resize and color-convert one 160x320x3 RGB frame: uint8 (h, w, 3) model image."""
    check_frame(rgb)
    img = rgb[spec.crop_top:spec.crop_bottom, spec.crop_left:spec.crop_right]
    if spec.resize_height is not None:
        img = cv2.resize(img, (spec.resize_width, spec.resize_height), interpolation=cv2.INTER_AREA)
    if spec.color_space == "yuv":
        img = cv2.cvtColor(img, cv2.COLOR_RGB2YUV)
    return np.ascontiguousarray(img)


def to_input_tensor(images: np.ndarray | torch.Tensor, spec: PreprocessSpec) -> torch.Tensor:
    """uint8 (N, h, w, 3) or (h, w, 3) images from crop_resize -> normalized float32 (N, 3, h, w)."""
    import torch  # imported here: reading specs and decoding frames needs no torch
    t = torch.as_tensor(images)
    if t.ndim == 3:
        t = t.unsqueeze(0)
    t = t.permute(0, 3, 1, 2).float()
    mean = torch.tensor(spec.mean, dtype=torch.float32).view(1, 3, 1, 1)
    std = torch.tensor(spec.std, dtype=torch.float32).view(1, 3, 1, 1)
    return (t - mean) / std


def jpeg_to_input(data: bytes, spec: PreprocessSpec) -> torch.Tensor:
    """The whole chain for one frame: JPEG bytes -> (1, 3, h, w) model input."""
    return to_input_tensor(crop_resize(decode_jpeg(data), spec), spec)


class FrameToModelImage:
    """decode_jpeg + crop_resize for one spec, fast and into a reused buffer.

    decode() keeps OpenCV's BGR frame; fill() crops and resizes it and converts the color of the
    small result only, into `batch` (uint8 (1, h, w, 3), reused for every frame). Cropping and
    INTER_AREA resizing work on each channel alike, so converting after them gives the same bytes
    as crop_resize(decode_jpeg(data), spec) (tests/test_export.py checks it on real frames).
    """

    def __init__(self, spec: PreprocessSpec):
        self.spec = spec
        h, w = spec.input_hw
        self.batch = np.empty((1, h, w, 3), np.uint8)
        self._resized = np.empty((h, w, 3), np.uint8) if spec.resize_height is not None else None
        self._code = cv2.COLOR_BGR2RGB if spec.color_space == "rgb" else cv2.COLOR_BGR2YUV

    def decode(self, data: bytes) -> np.ndarray:
        """The BGR frame of a 320x160 JPEG (ImageDecodeError otherwise, as decode_jpeg)."""
        if not data:
            raise ImageDecodeError("empty image")
        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ImageDecodeError(f"not a decodable image ({len(data)} bytes)")
        check_frame(bgr)
        return bgr

    def fill(self, bgr: np.ndarray) -> np.ndarray:
        """batch, holding the model image of this BGR frame."""
        s = self.spec
        img = bgr[s.crop_top:s.crop_bottom, s.crop_left:s.crop_right]
        if self._resized is not None:
            img = cv2.resize(img, (s.resize_width, s.resize_height), dst=self._resized, interpolation=cv2.INTER_AREA)
        out = cv2.cvtColor(img, self._code, dst=self.batch[0])
        if out is not self.batch[0] and not np.shares_memory(out, self.batch):
            self.batch[0] = out
        return self.batch
