"""A picture of a run: the track from above, the driven path colored by cross-track error."""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from drive_server.sim.render import get_texture
from drive_server.sim.track import Track

log = logging.getLogger(__name__)

PICTURE_LEVEL = 2          # texture mip level drawn (0.4 m per pixel)
CTE_SCALE_M = 2.0          # |cte| at which the path is fully red


def cte_color_bgr(abs_cte_m: float) -> tuple[int, int, int]:
    """Green (on center) -> yellow (1 m) -> red (>= CTE_SCALE_M)."""
    t = min(1.0, abs_cte_m / CTE_SCALE_M)
    if t < 0.5:
        return (0, 255, int(510 * t))
    return (0, int(255 * (2 - 2 * t)), 255)


def draw_run(track: Track, path: list[tuple[float, float, float]], summary: dict | None = None
             ) -> np.ndarray:
    """BGR image of the track with path [(x_m, y_m, cte_m), ...] drawn on it."""
    tex = get_texture(track)
    img = tex.levels[PICTURE_LEVEL].copy()
    scale = 1.0 / (1 << PICTURE_LEVEL)
    if len(path) >= 2:
        xy = np.array([(p[0], p[1]) for p in path])
        px = np.round((tex.to_tex(xy) + 0.5) * scale - 0.5).astype(np.int32)
        for i in range(1, len(px)):
            cv2.line(img, tuple(int(v) for v in px[i - 1]), tuple(int(v) for v in px[i]),
                     cte_color_bgr(abs(path[i][2])), 2, lineType=cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in px[0]), 6, (255, 255, 255), -1)
        cv2.circle(img, tuple(int(v) for v in px[-1]), 6, (0, 0, 0), -1)
    lines = [f"track {track.name}  {track.length_m:.0f} m"]
    if summary:
        lines.append(f"on track {summary.get('run_time_s', 0):.1f} s  end: {summary.get('end_reason', '?')}")
        lines.append(f"|cte| mean {summary.get('mean_abs_cte_m', 0):.2f} m  max "
                     f"{summary.get('max_abs_cte_m', 0):.2f} m  laps {summary.get('laps', 0)}")
    lines.append("path color: |cte| green 0 m, yellow 1 m, red >= 2 m; white dot start")
    # White text on a darkened box (an outline drawn with a thicker stroke does not line up:
    # OpenCV's Hershey glyph advance grows with the stroke thickness).
    font, font_scale = cv2.FONT_HERSHEY_SIMPLEX, 0.6
    width_px = max(cv2.getTextSize(t, font, font_scale, 1)[0][0] for t in lines)
    box = img[4:12 + 22 * len(lines), 4:min(img.shape[1], 16 + width_px)]
    box[:] = (box * 0.35).astype(np.uint8)
    for i, text in enumerate(lines):
        y = 24 + 22 * i
        cv2.putText(img, text, (10, y), font, font_scale, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def save_run_picture(track: Track, path: list[tuple[float, float, float]], out_png: str | Path,
                     summary: dict | None = None) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), draw_run(track, path, summary)):
        raise OSError(f"cannot write {out}")
    return out
