"""Camera images for the built-in simulator: 320x160 RGB frames like the Unity car's cameras.

How (fast path): the cameras are fixed to the car and the ground is a plane, so the map from a
camera pixel to the ground is a homography. The world is painted once, top-down, into a
texture (asphalt, yellow edge lines, red-and-white curbs on bends, dirt, grass) with a
mip pyramid (cv2.pyrDown: blurred, half resolution per level). Per frame, each band of image
rows is filled by one ``cv2.warpPerspective`` from the mip level whose texel size matches the
band's ground footprint (near rows sharp, far rows blurred: no aliasing shimmer), using the
homography  texture <- world <- car pose <- camera. Sky, hills and trees come from a 360 degree
panorama indexed by the car heading. A fixed hood overlay is drawn at the bottom like the
Unity car's hood. ``RayCastRenderer`` is the plain NumPy ray cast + cv2.remap reference
(same geometry, one texture level), used by the tests and as the benchmark baseline.

Camera model: vertical field of view 60 degrees, square pixels. The built-in profile's cameras
(CAMERAS) are mounted 1.6 m above the ground, pitched 9 degrees down, 0.4 m ahead of the car's
reference point, left/right cameras 1.0 m to either side; the Unity profile's
(drive_server.sim.profile) sit where the Unity car's prefab puts them, rotated by the prefab's
quaternion (pitch, yaw and roll), so their horizon is tilted and the sky is drawn per column.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from drive_server.sim.looks import Look, get_look
from drive_server.sim.track import CURB_RADIUS_M, Track
from models.core.vehicle import FRAME_HEIGHT as FRAME_H, FRAME_WIDTH as FRAME_W  # the frame size's one home

log = logging.getLogger(__name__)

FOV_V_DEG = 60.0
CAMERA_HEIGHT_M = 1.6
CAMERA_PITCH_DEG = 9.0
CAMERA_FORWARD_M = 0.4
SIDE_CAMERA_OFFSET_M = 1.0
TEXTURE_RES_M = 0.1          # metres per texel of mip level 0
TEXTURE_MARGIN_M = 50.0
MIP_LEVELS = 5
HORIZON_BAND_PX = 3          # panorama rows drawn below the horizon (distant hills/ground)
JPEG_QUALITY = 75          # Unity Texture2D.EncodeToJPG default

# colours, RGB
SKY_TOP = (96, 146, 214)
SKY_HORIZON = (190, 212, 236)
ASPHALT = (100, 100, 102)
EDGE_STRIP = (150, 150, 146)
YELLOW = (214, 182, 62)
CURB_RED = (196, 44, 42)
CURB_WHITE = (236, 236, 232)
DIRT = (186, 160, 112)
SAND = (196, 176, 128)
GRASS = (128, 134, 70)
DISTANT = (150, 146, 104)
HILL = (96, 122, 92)
TREE = (44, 74, 38)
TRUNK = (92, 70, 48)
HOOD = (62, 60, 58)
HOOD_RIM = (150, 148, 140)


@dataclass(frozen=True)
class Camera:
    name: str
    lateral_m: float               # + = left of the car's center line
    forward_m: float = CAMERA_FORWARD_M
    height_m: float = CAMERA_HEIGHT_M
    pitch_deg: float = CAMERA_PITCH_DEG
    fov_v_deg: float = FOV_V_DEG
    yaw_deg: float = 0.0           # + = turned right (informative when unity_rotation_xyzw is set)
    roll_deg: float = 0.0
    # the full orientation as a Unity quaternion (x, y, z, w) in the Unity car's frame (x right,
    # y up, z forward); None: pitch only (the built-in cameras)
    unity_rotation_xyzw: tuple[float, float, float, float] | None = None

    @property
    def focal_px(self) -> float:
        return (FRAME_H / 2) / math.tan(math.radians(self.fov_v_deg) / 2)

    @property
    def horizon_row(self) -> float:
        """Image row of the horizon at the image's center column."""
        if self.unity_rotation_xyzw is None:
            return (FRAME_H - 1) / 2 - self.focal_px * math.tan(math.radians(self.pitch_deg))
        return float(self.horizon_rows()[(FRAME_W - 1) // 2: FRAME_W // 2 + 1].mean())

    def horizon_rows(self) -> np.ndarray:
        """Image row of the horizon (the rays parallel to the ground) in every column."""
        m = self.ray_matrix()
        u = np.arange(FRAME_W, dtype=np.float64)
        return -(m[2, 0] * u + m[2, 2]) / m[2, 1]

    def ray_matrix(self) -> np.ndarray:
        """3x3 M with ray_car = M @ (u, v, 1): car frame X forward, Y left, Z up."""
        f = self.focal_px
        cx, cy = (FRAME_W - 1) / 2, (FRAME_H - 1) / 2
        if self.unity_rotation_xyzw is not None:
            # Unity camera: image right = local +x, image up = local +y, looking along local +z;
            # rotated into the Unity car frame, then (x right, y up, z fwd) -> (X fwd, Y left, Z up)
            pix = np.array([[1 / f, 0.0, -cx / f], [0.0, -1 / f, cy / f], [0.0, 0.0, 1.0]])
            to_sim = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
            return to_sim @ quaternion_matrix(self.unity_rotation_xyzw) @ pix
        th = math.radians(self.pitch_deg)
        fwd = np.array([math.cos(th), 0.0, -math.sin(th)])
        right = np.array([0.0, -1.0, 0.0])
        down = np.array([-math.sin(th), 0.0, -math.cos(th)])
        return np.stack([right / f, down / f, fwd - cx * right / f - cy * down / f], axis=1)

    def ground_from_image(self) -> np.ndarray:
        """Homography: image pixel (u, v, 1) -> ground point in the car frame (X, Y, 1)."""
        h = self.height_m
        # (X, Y) = C + h r_xy / (-r_z): numerator rows h*r_x - C_x*r_z, denominator -r_z
        proj = np.array([[h, 0.0, -self.forward_m], [0.0, h, -self.lateral_m], [0.0, 0.0, -1.0]])
        return proj @ self.ray_matrix()


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w) (Unity's, applied to column vectors)."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


#: the built-in profile's cameras (drive_server.sim.profile has both profiles)
CAMERAS = {
    "center": Camera("center", 0.0),
    "left": Camera("left", SIDE_CAMERA_OFFSET_M),
    "right": Camera("right", -SIDE_CAMERA_OFFSET_M),
}


def _rgb2bgr(c: tuple[int, int, int]) -> tuple[int, int, int]:
    return (c[2], c[1], c[0])


def _noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: int) -> np.ndarray:
    """Smooth value noise, float32 roughly N(0, 1), features about cell_px texels wide."""
    gh, gw = max(2, shape[0] // cell_px + 2), max(2, shape[1] // cell_px + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


class WorldTexture:
    """Top-down BGR painting of a track's world, with its mip pyramid."""

    def __init__(self, track: Track, res_m: float = TEXTURE_RES_M, margin_m: float = TEXTURE_MARGIN_M,
                 seed: int = 0, look: str | Look | None = None):
        self.track = track
        self.look = get_look(look)
        self.res_m = res_m
        x0, y0, x1, y1 = track.bounds_m
        self.x0 = x0 - margin_m
        self.y1 = y1 + margin_m
        self.w = int(math.ceil((x1 - x0 + 2 * margin_m) / res_m))
        self.h = int(math.ceil((y1 - y0 + 2 * margin_m) / res_m))
        # texture pixel <- world
        self.tex_from_world = np.array([[1 / res_m, 0, -self.x0 / res_m],
                                        [0, -1 / res_m, self.y1 / res_m],
                                        [0, 0, 1]], dtype=np.float64)
        self.levels = self._paint(np.random.default_rng(seed if track.seed is None else track.seed + seed))

    def to_tex(self, xy_m: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy_m, dtype=np.float64)
        return np.stack([(xy[..., 0] - self.x0) / self.res_m, (self.y1 - xy[..., 1]) / self.res_m], axis=-1)

    def _paint(self, rng: np.random.Generator) -> list[np.ndarray]:
        tr = self.track
        h, w = self.h, self.w
        lk = self.look
        GRASS_, SAND_, DIRT_ = lk.colour("GRASS", GRASS), lk.colour("SAND", SAND), lk.colour("DIRT", DIRT)
        # terrain everywhere: grass/sand mix by low-frequency noise, painted at 1/4 resolution
        lh, lw = (h + 3) // 4, (w + 3) // 4
        mix = np.clip(_noise(rng, (lh, lw), 100) * 0.6 + 0.5, 0, 1)[..., None]
        blotch = _noise(rng, (lh, lw), 6)[..., None] * 12 + _noise(rng, (lh, lw), 2)[..., None] * 8
        low = np.float32(GRASS_) * (1 - mix) + np.float32(SAND_) * mix + blotch
        low = cv2.cvtColor(np.clip(low, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
        level0 = cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)

        # signed distance (+ = right of the driving direction) and nearest sample of texels near
        # the road: distance transform to the rasterized center line, labels -> sample index
        line = np.full((h, w), 255, np.uint8)
        pts = np.round(self.to_tex(tr.points)).astype(np.int32)
        cv2.polylines(line, [pts], True, 0, 1, lineType=cv2.LINE_8)
        dist_px, labels = cv2.distanceTransformWithLabels(line, cv2.DIST_L2, cv2.DIST_MASK_5,
                                                          labelType=cv2.DIST_LABEL_PIXEL)
        zy, zx = np.nonzero(line == 0)
        zworld = np.stack([self.x0 + zx * self.res_m, self.y1 - zy * self.res_m], axis=1)
        zidx = np.empty(len(zworld), np.int64)
        for k in range(0, len(zworld), 512):
            zidx[k:k + 512] = tr.locate_many(zworld[k:k + 512])[2]
        lut = np.zeros(int(labels.max()) + 1, np.int32)
        lut[labels[zy, zx]] = zidx
        near_m = tr.half_width_m + 6.0
        by, bx = np.nonzero(dist_px < near_m / self.res_m)
        idx = lut[labels[by, bx]]
        del labels
        inside = np.zeros((h, w), np.uint8)
        cv2.fillPoly(inside, [pts], 1)
        inside_sign = -1.0 if tr.signed_area() > 0 else 1.0   # CCW: the interior is on the left
        d = dist_px[by, bx] * np.float32(self.res_m)
        d = np.where(inside[by, bx].astype(bool), inside_sign * d, -inside_sign * d)
        ad = np.abs(d)
        del dist_px, inside

        # curbs on bends: per-sample flag from the smoothed curvature
        k = np.abs(tr.curvature)
        win = 21
        ks = np.convolve(np.concatenate([k[-win:], k, k[:win]]), np.ones(win) / win, "same")[win:-win]
        bend = ks > 1.0 / CURB_RADIUS_M
        bend = np.convolve(np.concatenate([bend[-12:], bend, bend[:12]]).astype(float),
                           np.ones(25), "same")[12:-12] > 0
        curb_here = bend[idx]
        stripe_white = ((idx // 2) % 2).astype(bool)

        n = len(by)
        grain = rng.standard_normal(n).astype(np.float32)[:, None]
        streak = _noise(rng, (h // 8 + 1, w // 8 + 1), 2)[by // 8, bx // 8][:, None]
        col = level0[by, bx][:, ::-1].astype(np.float32)          # back to RGB
        dirt_w = 3.0 + 1.5 * np.abs(_noise(rng, (h // 16 + 1, w // 16 + 1), 8)[by // 16, bx // 16])
        hw = tr.half_width_m
        # soft blend from shoulder dirt into the terrain
        a = np.clip((hw + dirt_w - ad) / 1.5, 0, 1)[:, None]
        col = col * (1 - a) + (np.float32(DIRT_) + grain * 9 + streak * 8) * a
        layers = [
            (ad <= hw, lk.colour("ASPHALT", ASPHALT), 8, 6),
            ((ad <= hw) & (ad > hw - 0.25), lk.colour("EDGE_STRIP", EDGE_STRIP), 5, 3),
            ((ad > hw - 0.55) & (ad < hw - 0.35), lk.colour("YELLOW", YELLOW), 5, 3),
            (curb_here & (ad > hw) & (ad < hw + 0.9) & stripe_white, lk.colour("CURB_WHITE", CURB_WHITE), 3, 2),
            (curb_here & (ad > hw) & (ad < hw + 0.9) & ~stripe_white, lk.colour("CURB_RED", CURB_RED), 3, 2),
        ]
        for sel, colour, g_amp, s_amp in layers:
            col[sel] = np.float32(colour) + grain[sel] * g_amp + streak[sel] * s_amp
        level0[by, bx] = np.clip(col, 0, 255).astype(np.uint8)[:, ::-1]
        level0 = lk.light_bgr(level0)
        levels = [level0]
        for _ in range(1, MIP_LEVELS):
            levels.append(cv2.pyrDown(levels[-1]))
        return levels


def _paint_panorama(width: int, height: int, horizon: float, seed: int,
                    look: Look | None = None) -> np.ndarray:
    """360 degree BGR panorama: sky gradient, hills with trees, distant ground below the horizon."""
    lk = get_look(look)
    SKY_TOP_, SKY_HORIZON_ = lk.colour("SKY_TOP", SKY_TOP), lk.colour("SKY_HORIZON", SKY_HORIZON)
    HILL_, TREE_, TRUNK_ = lk.colour("HILL", HILL), lk.colour("TREE", TREE), lk.colour("TRUNK", TRUNK)
    rng = np.random.default_rng(seed)
    rows = np.arange(height, dtype=np.float32)[:, None]
    t = np.clip(rows / max(horizon, 1.0), 0, 1)[..., None]
    sky = (np.float32(SKY_TOP_) * (1 - t) + np.float32(SKY_HORIZON_) * t)
    pano = np.broadcast_to(sky, (height, width, 3)).copy()
    ang = np.arange(width) * (2 * math.pi / width)
    profile = np.zeros(width)
    for k in range(1, 9):
        profile += rng.uniform(0.3, 1.0) / k * np.sin(k * ang + rng.uniform(0, 2 * math.pi))
    profile = np.clip(profile, 0, None)
    hill_h = 4 + 22 * profile / max(profile.max(), 1e-6)
    shade = cv2.resize(rng.standard_normal((4, width // 12)).astype(np.float32), (width, height),
                       interpolation=cv2.INTER_CUBIC)
    for j in range(width):
        top = int(horizon - hill_h[j])
        if top < height:
            pano[max(top, 0):, j] = np.float32(HILL_) + shade[max(top, 0):, j, None] * 10
    canvas = np.ascontiguousarray(pano)
    for _ in range(int(width / 9)):
        x = int(rng.integers(0, width))
        base = int(horizon - hill_h[x] * rng.uniform(0.0, 0.9)) + 1
        th = int(rng.uniform(8, 30))
        tw = max(2, th // 4)
        for dx in (0, -width, width):
            cx = x + dx
            cv2.line(canvas, (cx, base), (cx, base - th // 3), TRUNK_, 1)
            tri = np.array([[cx - tw, base - th // 4], [cx + tw, base - th // 4], [cx, base - th]], np.int32)
            cv2.fillConvexPoly(canvas, tri, tuple(int(c + rng.integers(-10, 10)) for c in TREE_))
    below = int(math.ceil(horizon))
    canvas[below:] = np.float32(lk.colour("DISTANT", DISTANT))
    rgb = np.clip(canvas, 0, 255).astype(np.uint8)
    return lk.light_bgr(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _hood(cam: Camera, look: Look | None = None) -> tuple[int, np.ndarray, np.ndarray]:
    """(first row, BGR pixels, mask) of the car hood seen at the bottom of the frame."""
    lk = get_look(look)
    img = np.zeros((FRAME_H, FRAME_W, 3), np.uint8)
    mask = np.zeros((FRAME_H, FRAME_W), np.uint8)
    center = (FRAME_W // 2 + int(cam.lateral_m * 20), FRAME_H + 58)
    cv2.ellipse(mask, center, (230, 78), 0, 0, 360, 255, -1, lineType=cv2.LINE_AA)
    cv2.ellipse(img, center, (230, 78), 0, 0, 360, _rgb2bgr(lk.colour("HOOD_RIM", HOOD_RIM)), -1, lineType=cv2.LINE_AA)
    cv2.ellipse(img, (center[0], center[1] + 4), (226, 76), 0, 0, 360, _rgb2bgr(lk.colour("HOOD", HOOD)), -1,
                lineType=cv2.LINE_AA)
    rows = np.nonzero(mask.any(axis=1))[0]
    r0 = int(rows[0]) if len(rows) else FRAME_H
    return r0, lk.light_bgr(img[r0:]).copy(), (mask[r0:] > 127)


class Renderer:
    """Renders the three cameras of a car on one track (fast homography path)."""

    def __init__(self, track: Track, texture: WorldTexture | None = None, seed: int = 0,
                 look: str | Look | None = None, cameras: dict | None = None):
        """cameras: name -> Camera (default: the built-in profile's CAMERAS)."""
        self.track = track
        self.texture = texture or get_texture(track, look)
        self.look = self.texture.look
        self.seed = seed
        self.cams = {name: _CameraRig(cam, self.texture, seed)
                     for name, cam in (cameras or CAMERAS).items()}

    def render(self, x_m: float, y_m: float, heading_rad: float, camera: str = "center") -> np.ndarray:
        """BGR uint8 (160, 320, 3) frame of `camera` for the car pose (x, y, heading)."""
        return self.cams[camera].render(x_m, y_m, heading_rad)


def use_single_thread() -> None:
    """Run OpenCV single-threaded in this process: for 320x160 frames the thread pool costs more
    than it gains, badly so on a busy 2-core machine (measured: docs/simulator.md)."""
    cv2.setNumThreads(1)


def encode_jpeg(bgr: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


class _CameraRig:
    def __init__(self, cam: Camera, texture: WorldTexture, seed: int):
        self.cam = cam
        self.tex = texture
        self.img_to_car = cam.ground_from_image()
        f = cam.focal_px
        self.horizon = cam.horizon_row
        self.pano_w = int(round(2 * math.pi * f))
        u = np.arange(FRAME_W, dtype=np.float64)
        self.sky_row_idx = None
        if cam.unity_rotation_xyzw is None:
            self.sky_rows = min(FRAME_H, int(math.ceil(self.horizon)) + HORIZON_BAND_PX)
            alpha = np.arctan((u - (FRAME_W - 1) / 2) / f)          # + = right of the optical axis
        else:
            # a rolled camera: the horizon is tilted, so each column reads the panorama (painted
            # with its horizon at the center column's) shifted by its own horizon row; the
            # azimuth of each column's horizon ray gives its panorama column
            rows_h = cam.horizon_rows()
            self.sky_rows = min(FRAME_H, int(math.ceil(rows_h.max())) + HORIZON_BAND_PX)
            shift = np.round(rows_h - self.horizon).astype(np.int64)
            v = np.arange(self.sky_rows)[:, None]
            self.sky_row_idx = np.clip(v - shift[None, :], 0, self.sky_rows - 1)
            rays = cam.ray_matrix() @ np.stack([u, rows_h, np.ones_like(u)])
            alpha = -np.arctan2(rays[1], rays[0])
        self.pano = _get_panorama(self.pano_w, self.sky_rows, self.horizon, seed + (texture.track.seed or 0),
                                  texture.look)
        self.col_offset = -alpha * self.pano_w / (2 * math.pi)
        self.hood_r0, self.hood_img, self.hood_mask = _hood(cam, texture.look)
        self.bands = self._bands()
        self.border = tuple(int(c) for c in texture.look.light_bgr(
            np.uint8([[_rgb2bgr(texture.look.colour("GRASS", GRASS))]]))[0, 0])
        self.out = np.empty((FRAME_H, FRAME_W, 3), np.uint8)

    def _bands(self) -> list[tuple[int, int, int]]:
        """(row0, row1, mip level) bands covering the ground rows above the hood."""
        f = self.cam.focal_px
        th = math.radians(self.cam.pitch_deg)
        res = self.tex.res_m
        levels = []
        r_end = min(FRAME_H, self.hood_r0 + 40)
        rows = range(self.sky_rows, r_end)
        for v in rows:
            below = th + math.atan((v - (FRAME_H - 1) / 2) / f)
            dist = self.cam.height_m / math.tan(below)
            fp_v = dist / (f * math.sin(below))            # ground metres per pixel, vertical
            fp_h = dist / (f * math.cos(below))            # horizontal
            fp = math.sqrt(fp_v * fp_h)
            lvl = int(np.clip(math.floor(math.log2(max(fp / res, 1.0)) + 0.3), 0, MIP_LEVELS - 1))
            levels.append(lvl)
        bands = []
        start = self.sky_rows
        for i in range(1, len(levels) + 1):
            if i == len(levels) or levels[i] != levels[i - 1]:
                bands.append((start, self.sky_rows + i, levels[i - 1]))
                start = self.sky_rows + i
        return bands

    def homography(self, x_m: float, y_m: float, heading_rad: float) -> np.ndarray:
        """texture level-0 pixel <- image pixel."""
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        world_from_car = np.array([[c, -s, x_m], [s, c, y_m], [0, 0, 1]])
        return self.tex.tex_from_world @ world_from_car @ self.img_to_car

    def sky(self, heading_rad: float, out: np.ndarray) -> None:
        """Fill out[:sky_rows] with the panorama seen at this heading."""
        cols = (heading_rad * self.pano_w / (2 * math.pi) + self.col_offset).astype(np.int64) % self.pano_w
        if self.sky_row_idx is None:
            np.take(self.pano, cols, axis=1, out=out[:self.sky_rows])
        else:
            out[:self.sky_rows] = self.pano[self.sky_row_idx, cols[None, :]]

    def render(self, x_m: float, y_m: float, heading_rad: float) -> np.ndarray:
        out = self.out
        self.sky(heading_rad, out)
        h0 = self.homography(x_m, y_m, heading_rad)
        for r0, r1, lvl in self.bands:
            sc = 1.0 / (1 << lvl)
            off = 0.5 * sc - 0.5
            m = np.array([[sc, 0, off], [0, sc, off], [0, 0, 1]]) @ h0 @ np.array(
                [[1, 0, 0], [0, 1, r0], [0, 0, 1]], dtype=np.float64)
            cv2.warpPerspective(self.tex.levels[lvl], m, (FRAME_W, r1 - r0), dst=out[r0:r1],
                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=self.border)
        hood = out[self.hood_r0:]
        np.copyto(hood, self.hood_img, where=self.hood_mask[..., None])
        return out.copy()


class RayCastRenderer:
    """Reference renderer: per frame, a NumPy ray cast of every ground pixel, then one cv2.remap
    of mip level 0 (no mip selection). Same cameras, panorama and hood as Renderer."""

    def __init__(self, track: Track, texture: WorldTexture | None = None, seed: int = 0,
                 cameras: dict | None = None):
        self.fast = Renderer(track, texture, seed, cameras=cameras)
        self.tex = self.fast.texture
        u, v = np.meshgrid(np.arange(FRAME_W, dtype=np.float64), np.arange(FRAME_H, dtype=np.float64))
        self.uv1 = np.stack([u, v, np.ones_like(u)], axis=-1)

    def render(self, x_m: float, y_m: float, heading_rad: float, camera: str = "center") -> np.ndarray:
        rig = self.fast.cams[camera]
        cam = rig.cam
        out = np.empty((FRAME_H, FRAME_W, 3), np.uint8)
        rig.sky(heading_rad, out)
        r0 = rig.sky_rows
        # ray per pixel in the car frame, rotated into the world, intersected with z = 0
        rays = self.uv1[r0:] @ cam.ray_matrix().T
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        t = cam.height_m / -rays[..., 2]
        gx = cam.forward_m + t * rays[..., 0]
        gy = cam.lateral_m + t * rays[..., 1]
        wx = x_m + c * gx - s * gy
        wy = y_m + s * gx + c * gy
        mapx = ((wx - self.tex.x0) / self.tex.res_m).astype(np.float32)
        mapy = ((self.tex.y1 - wy) / self.tex.res_m).astype(np.float32)
        out[r0:] = cv2.remap(self.tex.levels[0], mapx, mapy, cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=rig.border)
        hood = out[rig.hood_r0:]
        np.copyto(hood, rig.hood_img, where=rig.hood_mask[..., None])
        return out


@lru_cache(maxsize=8)
def _get_panorama(width: int, height: int, horizon: float, seed: int, look: Look | None = None) -> np.ndarray:
    return _paint_panorama(width, height, horizon, seed, look)


_TEXTURES: dict[tuple, WorldTexture] = {}


def get_texture(track: Track, look: str | Look | None = None) -> WorldTexture:
    """The world texture of a track in a look, painted once per process (the two most recent are
    kept)."""
    lk = get_look(look)
    key = (track.name, track.seed, track.n, lk.name, id(lk))
    tex = _TEXTURES.get(key)
    if tex is None:
        tex = WorldTexture(track, look=lk)
        while len(_TEXTURES) >= 2:
            _TEXTURES.pop(next(iter(_TEXTURES)))
        _TEXTURES[key] = tex
        log.info("painted world texture for track %s (look %s): %dx%d texels", track.name, lk.name,
                 tex.w, tex.h)
    return tex
