"""The Unity simulator's camera as a pinhole over a flat road, and the views it would have seen.

A recorded center frame can be turned into the frame the same camera would have recorded had the
car stood somewhere else nearby: shifted sideways, moved forward, or yawed. Points on the road
(a plane `height_m` below the camera) move by a ground-plane homography; what lies above the
horizon is treated as far away and moves with the yaw only (the two maps agree at the horizon,
so the seam is continuous). The hood rows at the bottom belong to the car and are kept as
recorded. This is NVIDIA's DAVE-2 view synthesis ("End to End Learning for Self-Driving Cars",
2016), used here by the real-frame closed loop (models.evaluation.closedloop) and by training's viewpoint
augmentation (models.training.augment), with one calibration for both.

Frames: the car frame has X to the right, Y down, Z forward, origin at the camera; a pose is
(lateral_m to the right, forward_m, yaw_rad to the right = clockwise seen from above). The
calibration (`UNITY_CAMERA`) was measured on real recordings by models.evaluation.calibrate: the left and
right cameras are the center camera moved sideways, so warping the center frame to their
offset must reproduce them; consecutive center frames give the scale (the car moves
speed x dt forward between them).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from models.core.preprocess import FRAME_HEIGHT, FRAME_WIDTH

CALIBRATION_FILE = Path(__file__).with_name("unity_camera.json")


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera over a flat road (pixels of the 320x160 frame, square pixels)."""

    focal_px: float            # focal length in pixels (fx = fy)
    horizon_row: float         # image row of the horizon (sets the pitch)
    height_m: float            # camera height above the road
    side_offset_m: float       # lateral offset of the left/right cameras from the center one
    hood_row: int = FRAME_HEIGHT  # rows >= this show the car's own hood: never warped
    center_col: float = (FRAME_WIDTH - 1) / 2.0
    center_row: float = (FRAME_HEIGHT - 1) / 2.0
    yaw_rad: float = 0.0       # camera yawed right of the car's heading (Unity euler y)
    roll_rad: float = 0.0      # camera rolled counter-clockwise as seen from behind (Unity euler z)
    left_offset_m: float | None = None   # the left camera's offset (m, negative); None: -side_offset_m
    right_offset_m: float | None = None  # the right camera's offset (m); None: +side_offset_m

    @property
    def pitch_rad(self) -> float:
        """Downward pitch of the optical axis (horizon above the image center = looking down)."""
        return math.atan2(self.center_row - self.horizon_row, self.focal_px)

    @property
    def side_offset_heights(self) -> float:
        return self.side_offset_m / self.height_m

    def camera_offset_m(self, camera: str) -> float:
        """Lateral position (m, + right) of the named recording camera relative to the center one."""
        if camera == "center":
            return 0.0
        if camera == "left":
            return -self.side_offset_m if self.left_offset_m is None else self.left_offset_m
        if camera == "right":
            return self.side_offset_m if self.right_offset_m is None else self.right_offset_m
        raise ValueError(f"camera must be center, left or right, got {camera!r}")

    def car_to_camera(self) -> np.ndarray:
        """Rotation from the car frame (X right, Y down, Z forward, at the camera) to the camera
        frame: Unity's euler order (roll about Z, then pitch about X, then yaw about Y)."""
        return _rotation(self.pitch_rad, self.yaw_rad, self.roll_rad)

    def K(self) -> np.ndarray:
        return np.array([[self.focal_px, 0.0, self.center_col],
                         [0.0, self.focal_px, self.center_row],
                         [0.0, 0.0, 1.0]])

    def with_(self, **changes) -> "CameraModel":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CameraModel":
        return cls(**{k: d[k] for k in ("focal_px", "horizon_row", "height_m", "side_offset_m",
                                         "hood_row", "center_col", "center_row", "yaw_rad", "roll_rad",
                                         "left_offset_m", "right_offset_m") if k in d})


def _pitch_matrix(pitch_rad: float) -> np.ndarray:
    """Car frame -> camera frame for a camera pitched down by pitch_rad (rotation about X)."""
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _yaw_matrix(yaw_rad: float) -> np.ndarray:
    """New car frame -> original car frame for a car yawed right by yaw_rad (about Y)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rotation(pitch_rad: float, yaw_rad: float, roll_rad: float) -> np.ndarray:
    """Car frame -> camera frame for a camera pitched down, yawed right and rolled as Unity's
    Transform rotation (euler z, then x, then y) does. Unity's frame is X right, Y up, Z forward;
    ours flips Y, so the camera-to-car rotation is F R_unity F with F = diag(1, -1, 1)."""
    if yaw_rad == 0.0 and roll_rad == 0.0:
        return _pitch_matrix(pitch_rad)
    cx, sx = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    cz, sz = math.cos(roll_rad), math.sin(roll_rad)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    f = np.diag([1.0, -1.0, 1.0])
    camera_to_car = f @ (ry @ rx @ rz) @ f
    return camera_to_car.T


def ground_points(cam: CameraModel, u_px: np.ndarray, v_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(X_m right, Z_m forward) on the road of the pixels (u, v), in the car frame at the camera;
    NaN for pixels at or above the horizon."""
    K_inv = np.linalg.inv(cam.K())
    rays = np.stack([np.asarray(u_px, float), np.asarray(v_px, float), np.ones(np.shape(u_px))], axis=-1)
    d = rays @ (cam.car_to_camera().T @ K_inv).T          # camera ray -> car frame: R^T K^-1 p
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(d[..., 1] > 1e-6, cam.height_m / d[..., 1], np.nan)
    return d[..., 0] * s, d[..., 2] * s


def image_points(cam: CameraModel, x_m: np.ndarray, z_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (u, v) of the road points (X_m right, Z_m forward) of the car frame at the camera."""
    p = np.stack([np.asarray(x_m, float), np.full(np.shape(x_m), cam.height_m), np.asarray(z_m, float)], axis=-1)
    q = p @ (cam.K() @ cam.car_to_camera()).T
    return q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]


def view_homographies(cam: CameraModel, lateral_m: float = 0.0, forward_m: float = 0.0,
                      yaw_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(H_road, H_far): maps from a pixel of the new view to the pixel of the recorded frame.

    H_road = K Rp (I + t n^T / h) Ry Rp^T K^-1 for road points (n = the road's normal, down),
    H_far  = K Rp Ry Rp^T K^-1 for points at infinity (yaw only).
    """
    K = cam.K()
    K_inv = np.linalg.inv(K)
    Rp = cam.car_to_camera()
    Ry = _yaw_matrix(yaw_rad)
    t = np.array([lateral_m, 0.0, forward_m]) / cam.height_m
    n = np.array([0.0, 1.0, 0.0])
    H_road = K @ Rp @ (np.eye(3) + np.outer(t, n)) @ Ry @ Rp.T @ K_inv
    H_far = K @ Rp @ Ry @ Rp.T @ K_inv
    return H_road / H_road[2, 2], H_far / H_far[2, 2]


class ViewSynthesizer:
    """Warp recorded frames to nearby poses, reusing its buffers (one instance per thread).

    `rows` limits the work to the image rows a model needs (e.g. its crop); other rows of the
    output are left as in the recorded frame.
    """

    def __init__(self, cam: CameraModel, rows: tuple[int, int] = (0, FRAME_HEIGHT)):
        self.cam = cam
        top, bottom = rows
        if not 0 <= top < bottom <= FRAME_HEIGHT:
            raise ValueError(f"bad row range {rows}")
        self.top, self.bottom = top, bottom
        self._out = np.empty((FRAME_HEIGHT, FRAME_WIDTH, 3), np.uint8)
        # rows of the output that see the road (below the horizon, above the hood) and sky; with
        # a rolled camera the horizon is tilted: the rows it crosses are warped both ways and
        # composited pixel by pixel (both maps agree on the horizon, so the seam is continuous)
        h_min, h_max, self._ground = _horizon_split(cam, np.arange(FRAME_WIDTH, dtype=float),
                                                    np.arange(FRAME_HEIGHT, dtype=float))
        self.road_rows = (max(top, h_min), min(bottom, cam.hood_row))
        self.far_rows = (top, min(bottom, h_max))
        self._far = np.empty_like(self._out)

    def warp(self, rgb: np.ndarray, lateral_m: float = 0.0, forward_m: float = 0.0,
             yaw_rad: float = 0.0) -> np.ndarray:
        """The view from the pose (lateral_m right, forward_m, yaw_rad right) relative to the
        pose the frame was recorded at. Returns an internal buffer: copy it to keep it."""
        out = self._out
        out[:] = rgb
        if lateral_m == 0.0 and forward_m == 0.0 and yaw_rad == 0.0:
            return out
        H_road, H_far = view_homographies(self.cam, lateral_m, forward_m, yaw_rad)
        _warp_split(rgb, out, self._far, H_road, H_far, self.road_rows, self.far_rows, self._ground)
        return out


def _horizon_split(cam: CameraModel, u_frame: np.ndarray, v_frame: np.ndarray):
    """(h_min, h_max, ground) for an output image whose columns / rows sit at the frame pixel
    coordinates u_frame / v_frame: h_min is the first row with any road pixel, h_max the first
    row that is road all across (equal when the camera is not rolled), ground the boolean mask
    (rows x columns) of the pixels below the horizon."""
    r = (cam.car_to_camera().T @ np.linalg.inv(cam.K()))[1]   # car-frame Y of a pixel's ray
    dy = r[0] * u_frame[None, :] + r[1] * v_frame[:, None] + r[2]
    ground = dy > 0
    rows_all_ground = np.nonzero(ground.all(axis=1))[0]
    rows_any_ground = np.nonzero(ground.any(axis=1))[0]
    h_max = int(rows_all_ground[0]) if len(rows_all_ground) else len(v_frame)
    h_min = int(rows_any_ground[0]) if len(rows_any_ground) else len(v_frame)
    return h_min, h_max, ground


def _warp_split(src, out, far_buf, H_road, H_far, road_rows, far_rows, ground) -> None:
    """Warp src into out: road rows with H_road, far rows with H_far (maps from output pixels to
    src pixels); rows in both ranges take each pixel from the map its ground mask says."""
    w = out.shape[1]
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP

    def warp(H, r0, r1, dst):
        # output rows r0..r1 only: shift the output origin by r0
        T = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, r0], [0.0, 0.0, 1.0]])
        cv2.warpPerspective(src, H @ T, (w, r1 - r0), dst=dst[r0:r1], flags=flags,
                            borderMode=cv2.BORDER_REPLICATE)

    (g0, g1), (f0, f1) = road_rows, far_rows
    if g1 > g0:
        warp(H_road, g0, g1, out)
    if f1 > f0:
        b0, b1 = max(f0, g0), min(f1, g1)        # rows the tilted horizon crosses
        if b1 <= b0:
            warp(H_far, f0, f1, out)
            return
        warp(H_far, f0, f1, far_buf)
        out[f0:b0] = far_buf[f0:b0]
        sky = ~ground[b0:b1]
        out[b0:b1][sky] = far_buf[b0:b1][sky]
        out[b1:f1] = far_buf[b1:f1]


def _frame_from_model(spec, model_hw: tuple[int, int]) -> np.ndarray:
    """3x3 map from model-image pixel coordinates to 320x160 frame pixel coordinates (the
    crop and resize of models.core.preprocess.crop_resize, pixel centers aligned)."""
    h, w = model_hw
    sx = (spec.crop_right - spec.crop_left) / w
    sy = (spec.crop_bottom - spec.crop_top) / h
    return np.array([[sx, 0.0, spec.crop_left + 0.5 * sx - 0.5],
                     [0.0, sy, spec.crop_top + 0.5 * sy - 0.5],
                     [0.0, 0.0, 1.0]])


def warp_model_image(img: np.ndarray, spec, cam: CameraModel, lateral_m: float = 0.0,
                     yaw_rad: float = 0.0) -> np.ndarray:
    """The same view synthesis as ViewSynthesizer.warp, on a preprocessed model image (the
    crop_resize output of a recorded frame, any color space): training's viewpoint
    augmentation works on cached crops. Pixels that would come from outside the crop are
    replicated from its border, as those from outside the frame are in the closed loop."""
    h, w = img.shape[:2]
    A = _frame_from_model(spec, (h, w))
    A_inv = np.linalg.inv(A)
    H_road, H_far = view_homographies(cam, lateral_m, 0.0, yaw_rad)
    # model rows that see the road / the far scenery / the hood
    h_min, h_max, ground = _horizon_split(cam, A[0, 0] * np.arange(w) + A[0, 2], A[1, 1] * np.arange(h) + A[1, 2])
    hood = int(np.clip(math.ceil((cam.hood_row - A[1, 2]) / A[1, 1]), 0, h))
    out = img.copy()
    _warp_split(img, out, np.empty_like(img), A_inv @ H_road @ A, A_inv @ H_far @ A,
                (h_min, hood), (0, h_max), ground)
    return out


def road_error(a: np.ndarray, b: np.ndarray, rows: tuple[int, int], blur_px: float = 2.0) -> float:
    """Mean absolute gray-level difference of two frames over the road rows, both blurred
    (the photometric error the calibration minimizes)."""
    r0, r1 = rows
    ga = cv2.cvtColor(np.ascontiguousarray(a[r0:r1]), cv2.COLOR_RGB2GRAY).astype(np.float32)
    gb = cv2.cvtColor(np.ascontiguousarray(b[r0:r1]), cv2.COLOR_RGB2GRAY).astype(np.float32)
    if blur_px > 0:
        ga = cv2.GaussianBlur(ga, (0, 0), blur_px)
        gb = cv2.GaussianBlur(gb, (0, 0), blur_px)
    return float(np.mean(np.abs(ga - gb)))


def _load_defaults() -> tuple[CameraModel, float]:
    """The package's calibration (camera, car wheelbase), read once; before the first
    calibration: Unity's default 60 deg camera and the built-in car's 2.6 m."""
    try:
        data = json.loads(CALIBRATION_FILE.read_text())
        return CameraModel.from_dict(data["camera"]), float(data["car"]["wheelbase_m"])
    except FileNotFoundError:
        return CameraModel(focal_px=FRAME_HEIGHT / 2 / math.tan(math.radians(30)), horizon_row=60.0,
                           height_m=1.5, side_offset_m=0.9, hood_row=137), 2.6


#: The Unity camera and the car's effective wheelbase (yaw rate vs steering), measured by
#: models.evaluation.calibrate and shipped in models/evaluation/unity_camera.json.
UNITY_CAMERA, UNITY_WHEELBASE_M = _load_defaults()
