"""Training augmentations on preprocessed uint8 model images (the output of crop_resize).

Each augmentation works on an (h, w, 3) uint8 image in the model's color space and returns a
new uint8 image plus the adjusted steering. Geometric amounts are given in pixels of the
320x160 camera frame and scaled to the model image, so one setting means the same for LaksNet
(200 px wide) and NVIDIA (320 px wide).

- viewpoint (the default geometric augmentation, NVIDIA DAVE-2's): with probability
  `view_prob`, the view from a pose shifted sideways by up to +-`view_lateral_m` and yawed by
  up to +-`view_yaw_rad`, synthesized with the calibrated ground-plane homography of the
  Unity camera (models.evaluation.camera.warp_model_image, the same geometry the real-frame closed loop
  drives on), labelled with the steering that returns the car to the path within
  `return_distance_m` (models.core.vehicle.corrective_steering). With an `Anchor` (labels anchored
  on the road, models.training.dataset), the view's pose is added to the frame's own pose relative to
  the road centre and the label brings the car back to the road's centre line instead:
  corrective_steering(feedforward, view lateral + frame lateral, view yaw + frame yaw).
  `view_around`: "recorded" (default) draws the view's shift and yaw around the recorded pose;
  "road" draws the view's pose on the road, within +-`view_lateral_m` / +-`view_yaw_rad` of the
  road's centre line, where the anchor gives the frame's own pose (elsewhere around the recorded
  pose): the poses a road-centred car drives in, which a driver 2 m off the centre (the jungle's
  lane drivers) never shows. The warp that takes is clipped to +-`view_max_lateral_m` /
  +-`view_max_yaw_rad`, the real-frame closed loop's view and heading limits.
- flip: mirror left/right, steering -> -steering (probability `flip_prob`).
- rotation / shift (the older pixel augmentations, off by default): rotation uniform in
  +-`rotation_deg` around the image center, steering unchanged; horizontal translation uniform
  in +-`shift_px` frame pixels, steering += shift * `steering_per_shift_px`.
- photometric, for the graphics settings users run: brightness (luma x [1 - b, 1 + b/2]),
  contrast and saturation (x [1 - c, 1 + c]), a Gaussian blur (probability `blur_prob`, sigma up
  to `blur_sigma_px` frame pixels), JPEG re-encoding (probability `jpeg_prob`, quality from
  `jpeg_quality_min` to 95), and shadows: with probability `shadow_prob`, a random
  quadrilateral spanning the image top to bottom gets its luma multiplied by [0.4, 0.8].
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from models.evaluation.camera import UNITY_CAMERA, UNITY_WHEELBASE_M, warp_model_image
from models.core.vehicle import corrective_steering


VIEW_AROUND = ("recorded", "road")


@dataclass(frozen=True)
class AugmentConfig:
    flip_prob: float = 0.5
    rotation_deg: float = 0.0
    shift_px: float = 0.0                  # in 320x160 frame pixels
    steering_per_shift_px: float = 0.004   # steering units per frame pixel of shift
    brightness: float = 0.4
    shadow_prob: float = 0.3
    view_prob: float = 0.5
    view_lateral_m: float = 1.0
    view_yaw_rad: float = 0.1
    return_distance_m: float = 10.0
    contrast: float = 0.3
    saturation: float = 0.3
    blur_prob: float = 0.2
    blur_sigma_px: float = 1.5
    jpeg_prob: float = 0.3
    jpeg_quality_min: int = 25
    view_around: str = "recorded"          # or "road": views drawn around the road's centre line (anchored frames)
    view_max_lateral_m: float = 2.0        # view_around "road": the largest warp (the closed loop's view limit)
    view_max_yaw_rad: float = 0.3          # and turn (the closed loop's measured heading limit)

    def __post_init__(self):
        if self.view_around not in VIEW_AROUND:
            raise ValueError(f"view_around {self.view_around!r}: use one of {', '.join(VIEW_AROUND)}")
        if not (self.view_max_lateral_m > 0 and self.view_max_yaw_rad > 0):
            raise ValueError(f"view_max_lateral_m {self.view_max_lateral_m:g} and view_max_yaw_rad "
                             f"{self.view_max_yaw_rad:g}: both must be > 0")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def none(cls) -> "AugmentConfig":
        return cls(flip_prob=0.0, rotation_deg=0.0, shift_px=0.0, steering_per_shift_px=0.0,
                   brightness=0.0, shadow_prob=0.0, view_prob=0.0, contrast=0.0, saturation=0.0,
                   blur_prob=0.0, jpeg_prob=0.0)

    @property
    def enabled(self) -> bool:
        return any((self.flip_prob, self.rotation_deg, self.shift_px, self.brightness, self.shadow_prob,
                    self.view_prob, self.contrast, self.saturation, self.blur_prob, self.jpeg_prob))


class Anchor(NamedTuple):
    """A training image's pose relative to the line its labels steer back to (the road's centre
    line), and the feed-forward steering (the driver's, smoothed: the road's curvature)."""
    feedforward: float
    lateral_m: float          # + = the camera is right of the line
    yaw_rad: float            # + = yawed right of the road direction


class ViewPose(NamedTuple):
    """A training image's camera pose relative to the road centre (the auxiliary pose head's target)."""
    lateral_m: float          # + = right of the centre line
    yaw_rad: float            # + = yawed right of the road direction


def anchor_pose(anchor: Anchor | None) -> ViewPose | None:
    """The recorded image's own pose relative to the road centre, None without an anchor."""
    return ViewPose(anchor.lateral_m, anchor.yaw_rad) if anchor is not None else None


def anchored_steering(anchor: Anchor, lateral_m: float = 0.0, yaw_rad: float = 0.0,
                      return_distance_m: float = AugmentConfig.return_distance_m,
                      wheelbase_m: float | None = None) -> float:
    """The label of a view lateral_m / yaw_rad away from the anchored image's own pose."""
    return corrective_steering(anchor.feedforward, anchor.lateral_m + lateral_m, anchor.yaw_rad + yaw_rad,
                               wheelbase_m or UNITY_WHEELBASE_M, return_distance_m)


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


def contrast(img: np.ndarray, factor: float, color_space: str = "rgb") -> np.ndarray:
    """Luma spread around its mean scaled by factor (chroma untouched)."""
    out = img.astype(np.float32)
    if color_space == "yuv":
        y = out[..., 0]
        out[..., 0] = (y - y.mean()) * factor + y.mean()
    else:
        gray = out.mean()
        out = (out - gray) * factor + gray
    return np.clip(out, 0, 255).astype(np.uint8)


def saturation(img: np.ndarray, factor: float, color_space: str = "rgb") -> np.ndarray:
    """Color saturation scaled by factor (0: gray)."""
    out = img.astype(np.float32)
    if color_space == "yuv":
        out[..., 1:] = (out[..., 1:] - 128.0) * factor + 128.0
    else:
        gray = out @ np.array([0.299, 0.587, 0.114], np.float32)
        out = (out - gray[..., None]) * factor + gray[..., None]
    return np.clip(out, 0, 255).astype(np.uint8)


def blur(img: np.ndarray, sigma_model_px: float) -> np.ndarray:
    return cv2.GaussianBlur(img, (0, 0), sigma_model_px)


def jpeg_roundtrip(img: np.ndarray, quality: int, color_space: str = "rgb") -> np.ndarray:
    """Encode and decode as JPEG at `quality` (the artefacts of a lower graphics/JPEG setting)."""
    rgb = cv2.cvtColor(img, cv2.COLOR_YUV2RGB) if color_space == "yuv" else img
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        return img
    out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return cv2.cvtColor(out, cv2.COLOR_RGB2YUV) if color_space == "yuv" else out


def viewpoint(img: np.ndarray, steering: float, spec, lateral_m: float, yaw_rad: float,
              return_distance_m: float, camera=None, wheelbase_m: float | None = None,
              anchor: Anchor | None = None) -> tuple[np.ndarray, float]:
    """The model image seen from a pose lateral_m right / yaw_rad right of the recorded one, and
    the steering that brings the car back to the path within return_distance_m (to the anchor's
    line, when given: the road's centre line, instead of the recorded path)."""
    cam = camera or UNITY_CAMERA
    out = warp_model_image(img, spec, cam, lateral_m, yaw_rad)
    if anchor is not None:
        return out, anchored_steering(anchor, lateral_m, yaw_rad, return_distance_m, wheelbase_m)
    return out, corrective_steering(steering, lateral_m, yaw_rad, wheelbase_m or UNITY_WHEELBASE_M,
                                    return_distance_m)


def augment(img: np.ndarray, steering: float, cfg: AugmentConfig, rng: np.random.Generator,
            frame_to_model_x: float = 1.0, color_space: str = "rgb", spec=None,
            anchor: Anchor | None = None) -> tuple[np.ndarray, float]:
    """Apply the configured random augmentations. frame_to_model_x = model width / crop width;
    `spec` (the model's PreprocessSpec) is needed by the viewpoint synthesis; `anchor` (the
    image's pose relative to the road centre) labels its views toward the road's centre line."""
    img, steering, _ = augment_with_pose(img, steering, cfg, rng, frame_to_model_x, color_space, spec, anchor)
    return img, steering


def photometric_only(img: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator, spec) -> np.ndarray:
    """cfg's photometric draw on a model image of `spec` (augment without its flip and views)."""
    photometric = dataclasses.replace(cfg, flip_prob=0.0, view_prob=0.0)
    frame_to_model_x = spec.input_hw[1] / (spec.crop_right - spec.crop_left)
    return augment(img, 0.0, photometric, rng, frame_to_model_x, spec.color_space, None)[0]


def augment_with_pose(img: np.ndarray, steering: float, cfg: AugmentConfig, rng: np.random.Generator,
                      frame_to_model_x: float = 1.0, color_space: str = "rgb", spec=None,
                      anchor: Anchor | None = None, view: tuple[float, float] | None = None
                      ) -> tuple[np.ndarray, float, ViewPose | None]:
    """augment(), and the returned image's pose relative to the road centre (the anchor's pose
    plus the synthesized view's shift and yaw, mirrored by a flip), or None where it is not known:
    no anchor, or a pixel shift/rotation, whose pose change the ground geometry does not give.
    The same random draws as augment(), so the image and label are the same. `view` (lateral m,
    yaw rad): this view is synthesized, always, in place of the random one (a pose the closed loop
    drove the car to, models.training.dagger); the rest of the draw is the same."""
    pose = anchor_pose(anchor)
    if view is None and cfg.view_prob > 0 and spec is not None and rng.random() < cfg.view_prob:
        lateral_m = rng.uniform(-cfg.view_lateral_m, cfg.view_lateral_m)
        yaw_rad = rng.uniform(-cfg.view_yaw_rad, cfg.view_yaw_rad)
        if cfg.view_around == "road" and anchor is not None:     # the drawn pose is the road's, not the warp
            lateral_m = float(np.clip(lateral_m - anchor.lateral_m, -cfg.view_max_lateral_m, cfg.view_max_lateral_m))
            yaw_rad = float(np.clip(yaw_rad - anchor.yaw_rad, -cfg.view_max_yaw_rad, cfg.view_max_yaw_rad))
        view = (lateral_m, yaw_rad)
    if view is not None:
        if spec is None:
            raise ValueError("a fixed view needs the model's PreprocessSpec (spec)")
        img, steering = viewpoint(img, steering, spec, view[0], view[1], cfg.return_distance_m, anchor=anchor)
        if pose is not None:
            pose = ViewPose(pose.lateral_m + view[0], pose.yaw_rad + view[1])
    dx_frame = rng.uniform(-cfg.shift_px, cfg.shift_px) if cfg.shift_px > 0 else 0.0
    angle_deg = rng.uniform(-cfg.rotation_deg, cfg.rotation_deg) if cfg.rotation_deg > 0 else 0.0
    if dx_frame or angle_deg:
        # One warp for rotation about the center followed by the shift (same result as rotate + shift).
        h, w = img.shape[:2]
        m = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), angle_deg, 1.0)
        m[0, 2] += dx_frame * frame_to_model_x
        img = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        steering += dx_frame * cfg.steering_per_shift_px
        pose = None
    if cfg.brightness > 0:
        img = brightness(img, rng.uniform(1.0 - cfg.brightness, 1.0 + cfg.brightness / 2), color_space)
    if cfg.contrast > 0:
        img = contrast(img, rng.uniform(1.0 - cfg.contrast, 1.0 + cfg.contrast), color_space)
    if cfg.saturation > 0:
        img = saturation(img, rng.uniform(1.0 - cfg.saturation, 1.0 + cfg.saturation), color_space)
    if cfg.shadow_prob > 0 and rng.random() < cfg.shadow_prob:
        img = shadow(img, rng, color_space)
    if cfg.blur_prob > 0 and rng.random() < cfg.blur_prob:
        img = blur(img, rng.uniform(0.3, cfg.blur_sigma_px) * frame_to_model_x)
    if cfg.jpeg_prob > 0 and rng.random() < cfg.jpeg_prob:
        img = jpeg_roundtrip(img, int(rng.integers(cfg.jpeg_quality_min, 96)), color_space)
    if cfg.flip_prob > 0 and rng.random() < cfg.flip_prob:
        img, steering = flip(img, steering)
        if pose is not None:
            pose = ViewPose(-pose.lateral_m, -pose.yaw_rad)
    return img, float(np.clip(steering, -1.0, 1.0)), pose
