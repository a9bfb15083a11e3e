"""Training augmentations on preprocessed uint8 model images (the output of crop_resize).

Each augmentation works on an (h, w, 3) uint8 image in the model's color space and returns a
new uint8 image plus the adjusted steering. Geometric amounts are given in pixels of the
320x160 camera frame and scaled to the model image, so one setting means the same for LaksNet
(200 px wide) and NVIDIA (320 px wide).

- flip: mirror left/right, steering -> -steering (probability `flip_prob`).
- rotation: uniform in +-`rotation_deg` around the image center; steering unchanged.
- shift: horizontal translation uniform in +-`shift_px` frame pixels, steering +=
  shift * `steering_per_shift_px` (the image moves right = the car sits further left = steer
  right, positive). Borders are replicated.
- brightness: the luma scaled by a factor uniform in [1 - brightness, 1 + brightness/2].
- shadow: with probability `shadow_prob`, a random quadrilateral spanning the image top to
  bottom gets its luma multiplied by a factor in [0.4, 0.8].
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    flip_prob: float = 0.5
    rotation_deg: float = 5.0
    shift_px: float = 30.0                 # in 320x160 frame pixels
    steering_per_shift_px: float = 0.004   # steering units per frame pixel of shift
    brightness: float = 0.4
    shadow_prob: float = 0.3

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def none(cls) -> "AugmentConfig":
        return cls(flip_prob=0.0, rotation_deg=0.0, shift_px=0.0, steering_per_shift_px=0.0,
                   brightness=0.0, shadow_prob=0.0)

    @property
    def enabled(self) -> bool:
        return any((self.flip_prob, self.rotation_deg, self.shift_px, self.brightness, self.shadow_prob))


def flip(img: np.ndarray, steering: float) -> tuple[np.ndarray, float]:
    return np.ascontiguousarray(img[:, ::-1]), -steering


def rotate(img: np.ndarray, angle_deg: float) -> np.ndarray:
    h, w = img.shape[:2]
    m = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), angle_deg, 1.0)
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def shift(img: np.ndarray, dx_model_px: float) -> np.ndarray:
    h, w = img.shape[:2]
    m = np.float32([[1, 0, dx_model_px], [0, 1, 0]])
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _luma_scale(img: np.ndarray, factor: np.ndarray | float, color_space: str) -> np.ndarray:
    out = img.astype(np.float32)
    if color_space == "yuv":
        out[..., 0] *= factor if np.isscalar(factor) else factor[..., 0]
    else:
        out *= factor if np.isscalar(factor) else factor
    return np.clip(out, 0, 255).astype(np.uint8)


def brightness(img: np.ndarray, factor: float, color_space: str = "rgb") -> np.ndarray:
    return _luma_scale(img, float(factor), color_space)


def shadow(img: np.ndarray, rng: np.random.Generator, color_space: str = "rgb") -> np.ndarray:
    h, w = img.shape[:2]
    x_top = rng.uniform(0, w, size=2)
    x_bot = rng.uniform(0, w, size=2)
    poly = np.array([[x_top.min(), 0], [x_top.max(), 0], [x_bot.max(), h], [x_bot.min(), h]], np.int32)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(mask, poly, 1)
    factor = np.where(mask[..., None] == 1, rng.uniform(0.4, 0.8), 1.0).astype(np.float32)
    return _luma_scale(img, factor, color_space)


def augment(img: np.ndarray, steering: float, cfg: AugmentConfig, rng: np.random.Generator,
            frame_to_model_x: float = 1.0, color_space: str = "rgb") -> tuple[np.ndarray, float]:
    """Apply the configured random augmentations. frame_to_model_x = model width / crop width."""
    dx_frame = rng.uniform(-cfg.shift_px, cfg.shift_px) if cfg.shift_px > 0 else 0.0
    angle_deg = rng.uniform(-cfg.rotation_deg, cfg.rotation_deg) if cfg.rotation_deg > 0 else 0.0
    if dx_frame or angle_deg:
        # One warp for rotation about the center followed by the shift (same result as rotate + shift).
        h, w = img.shape[:2]
        m = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), angle_deg, 1.0)
        m[0, 2] += dx_frame * frame_to_model_x
        img = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        steering += dx_frame * cfg.steering_per_shift_px
    if cfg.brightness > 0:
        img = brightness(img, rng.uniform(1.0 - cfg.brightness, 1.0 + cfg.brightness / 2), color_space)
    if cfg.shadow_prob > 0 and rng.random() < cfg.shadow_prob:
        img = shadow(img, rng, color_space)
    if cfg.flip_prob > 0 and rng.random() < cfg.flip_prob:
        img, steering = flip(img, steering)
    return img, float(np.clip(steering, -1.0, 1.0))
