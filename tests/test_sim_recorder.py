"""Built-in simulator: recording mode (Unity format, read back by models.recordings.drivelog), env, metrics,
rendering."""
import csv
import re

import numpy as np
import pytest

from drive_server.sim.conditions import Conditions
from drive_server.sim import RECORD_HZ
from drive_server.sim.env import SimEnv
from drive_server.sim.metrics import autonomy_pct
from drive_server.sim.recorder import csharp_float, record
from drive_server.sim.render import RayCastRenderer, Renderer
from drive_server.sim.track import get_track
from drive_server.sim.world import World
from models.core.preprocess import decode_jpeg
from models.recordings.drivelog import read_recording

NAME_RE = re.compile(r"^(center|left|right)_\d{4}_\d{2}_\d{2}_\d{2}_\d{2}_\d{2}_\d{3}\.jpg$")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    summary = record(out, track="meadow", duration_s=8.0, expert_seed=1)
    return out, summary


def test_recording_is_unity_format(recording):
    out, summary = recording
    text = (out / "driving_log.csv").read_text()
    rows = list(csv.reader(text.splitlines()))
    assert len(rows) == summary["rows"] == pytest.approx(8.0 * RECORD_HZ, abs=1)
    assert not rows[0][0].startswith("center")          # no header
    for row in rows:
        assert len(row) == 7
        for col, cam in zip(row[:3], ("center", "left", "right")):
            assert col.startswith("/") and "/IMG/" in col       # absolute paths
            name = col.rsplit("/", 1)[1]
            assert NAME_RE.match(name) and name.startswith(cam)
        steering = float(row[3])
        assert -1.0 <= steering <= 1.0
        assert 0.0 <= float(row[4]) <= 1.0 and 0.0 <= float(row[5]) <= 1.0
        assert 0.0 <= float(row[6]) <= 30.0
    # 15 Hz synthetic clock: file names 66-67 ms apart
    stamps = [int(r[0][-7:-4]) + 1000 * int(r[0][-10:-8]) for r in rows[:10]]
    gaps = np.diff(stamps)
    assert np.all((gaps >= 60) & (gaps <= 75))
    img = decode_jpeg((out / "IMG" / rows[3][0].rsplit("/", 1)[1]).read_bytes())
    assert img.shape == (160, 320, 3)


def test_models_reader_reads_it_with_no_special_case(recording):
    out, summary = recording
    rec = read_recording(out)
    assert len(rec.rows) == summary["rows"]
    assert rec.report.rows_skipped == 0
    r = rec.rows[10]
    assert r.left is not None and r.right is not None and r.center.exists()
    steer = np.array([x.steering for x in rec.rows])
    assert steer.std() > 0.02          # the expert weaves and recovers: varied labels


def test_side_cameras_see_the_road_shifted(recording):
    w = World("lake")
    w.reset(50.0)
    c, left, right = (w.frame_rgb(cam).astype(int) for cam in ("center", "left", "right"))
    assert np.abs(c - left).mean() > 3 and np.abs(c - right).mean() > 3
    # the left camera sees the (gray) road more to its right than the center camera
    def road_center_col(img):
        row = img[110]
        gray = (np.abs(row[:, 0] - row[:, 2]) < 12) & (row[:, 0] < 140) & (row[:, 0] > 60)
        return np.nonzero(gray)[0].mean()
    assert road_center_col(left) > road_center_col(c) > road_center_col(right)


def test_csharp_float_format():
    assert csharp_float(0.0) == "0"
    assert csharp_float(0.15) == "0.15"
    assert csharp_float(30.19003) == "30.19003"
    assert csharp_float(7.843922e-05) == "7.843922E-05"
    assert csharp_float(-0.25) == "-0.25"


def test_fast_renderer_matches_ray_cast_reference():
    t = get_track("lake")
    fast = Renderer(t)
    ref = RayCastRenderer(t, fast.texture)
    for s, cte in ((0, 0), (300, 1.0), (650, -2.0)):
        x, y, h = t.pose_at(s, cte)
        a = fast.render(x, y, h).astype(int)
        b = ref.render(x, y, h).astype(int)
        # same geometry: near rows (mip level 0 in both) agree to the pixel
        assert np.abs(a[100:135] - b[100:135]).mean() < 2.0
        assert np.abs(a - b).mean() < 4.0


def test_env_gym_conventions():
    env = SimEnv(track="lake", max_duration_s=1.0)
    obs, info = env.reset(seed=0)
    assert obs.shape == (160, 320, 3) and obs.dtype == np.uint8
    assert {"speed_mph", "cte_m", "lap", "off_track"} <= set(info)
    total = 0.0
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step((0.0, 0.5))
        total += reward
        if terminated or truncated:
            break
    assert truncated and not terminated
    assert info["speed_mph"] > 3.0 and total == pytest.approx(info["distance_m"]) and total > 0.3
    # steering hard right from the center of the road ends the episode off track
    env2 = SimEnv(track="lake", max_duration_s=30.0)
    env2.reset(options={"start_s_m": 100.0})
    for _ in range(600):
        _, _, terminated, truncated, info = env2.step((1.0, 0.4))
        if terminated or truncated:
            break
    assert terminated and info["off_track"] and info["cte_m"] > 0


def test_env_takes_the_harder_conditions():
    plain = SimEnv(track="lake")
    dusk = SimEnv(track="lake", conditions=Conditions(look="dusk", latency_ms=100.0))
    obs_plain, _ = plain.reset(seed=0)
    obs_dusk, _ = dusk.reset(seed=0)
    assert float(np.abs(obs_plain.astype(int) - obs_dusk.astype(int)).mean()) > 5.0   # other colours
    # with 100 ms latency a steering command has not reached the wheels after one 50 ms step
    _, _, _, _, info_plain = plain.step((1.0, 0.0))
    _, _, _, _, info_dusk = dusk.step((1.0, 0.0))
    assert abs(dusk.world.car.state.wheel_angle_deg) < abs(plain.world.car.state.wheel_angle_deg)


def test_autonomy_mode_resets_and_scores():
    assert autonomy_pct(0, 100.0) == 100.0
    assert autonomy_pct(2, 60.0) == pytest.approx(80.0)
    w = World("lake", mode="autonomy")
    w.reset(100.0, start_speed_mph=10.0)
    w.car.command(0.3, 0.1)         # keeps drifting right: interventions, but never off track
    w.advance(20.0)
    m = w.metrics.summary()
    assert not m["off_track"] and m["interventions"] >= 2
    assert m["autonomy_pct"] == pytest.approx(autonomy_pct(m["interventions"], m["run_time_s"]))
    assert m["max_abs_cte_m"] < 1.5
