"""Built-in simulator as a client of OUR real drive server (subprocess, real Socket.IO stack)."""
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

from server_process import start_drive_server

import pytest
import torch

from drive_server.sim import LOCKSTEP_DT_S
from drive_server.sim.session import drive_session

ROOT = Path(__file__).resolve().parents[1]


def _random_checkpoint(path: Path) -> Path:
    from models.core.checkpoint import save_checkpoint
    from models.core.registry import create_model, get_preprocess
    torch.manual_seed(0)
    model = create_model("laksnet")
    save_checkpoint(path, model, "laksnet", {}, get_preprocess("laksnet"), {"note": "random init (test)"})
    return path


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("simserver")
    srv = start_drive_server(_random_checkpoint(tmp / "random.pt"), tmp / "runs")
    yield srv
    srv.stop()


def _latest_run(log_dir: Path, after: set) -> Path:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        runs = [p for p in log_dir.glob("*")
                if p.is_dir() and p not in after and (p / "summary.json").exists()]
        if runs:
            return sorted(runs)[-1]
        time.sleep(0.1)
    raise AssertionError("the server wrote no finished run folder")


def test_drives_our_server_like_unity(server, tmp_path):
    before = set(server.log_dir.glob("*")) if server.log_dir.exists() else set()
    result = drive_session("127.0.0.1", server.port, duration_s=4.0, out_dir=tmp_path)
    assert result["end_reason"] in ("duration", "off_track")
    # two chains from the connect; every reply but the last one triggers one telemetry
    assert result["frames"] == result["replies"] + 1
    assert result["replies"] == pytest.approx(result["run_time_s"] / LOCKSTEP_DT_S, abs=1)
    assert (tmp_path / "sim_track.png").stat().st_size > 10_000
    run = _latest_run(server.log_dir, before)
    with (run / "telemetry.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    # the server answered every telemetry we sent (the last one may be cut off by our close)
    assert result["frames"] - 1 <= len(rows) <= result["frames"]
    assert all(r["event"] == "steer" and not r["error"] for r in rows)
    # telemetry steering is the wheel angle in DEGREES: 25x the normalized command it follows
    sent = [float(r["sent_steering"]) for r in rows]
    wheel_deg = [float(r["telemetry_steering_deg"]) for r in rows]
    steady = [(w, s) for w, s, s_prev in zip(wheel_deg[6:], sent[5:], sent[4:]) if abs(s) > 0.01]
    assert steady, "the model never steered"
    ratios = sorted(w / s for w, s in steady)
    assert 15 < ratios[len(ratios) // 2] < 30
    speeds = [float(r["speed_mph"]) for r in rows]
    assert max(speeds) > 2.0          # the PI controller's throttle moved the car


def _builtin_run(model: Path, log_dir: Path, *extra: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-m", "drive_server", "--model", str(model), "--simulator", "builtin",
         "--log-dir", str(log_dir), "--log-level", "WARNING", *extra],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    text = proc.stdout
    return json.loads(text[text.index("\n{") + 1:])


def test_lockstep_is_deterministic(tmp_path):
    """Same seed, same checkpoint, lockstep through `python -m drive_server --simulator builtin`
    (the server uses the fixed LOCKSTEP_DT_S for its PI controller) -> same summary."""
    model = _random_checkpoint(tmp_path / "random.pt")
    a = _builtin_run(model, tmp_path / "a", "--duration", "3", "--seed", "7")
    b = _builtin_run(model, tmp_path / "b", "--duration", "3", "--seed", "7")
    keys = ("run_time_s", "distance_m", "mean_abs_cte_m", "max_abs_cte_m", "mean_speed_mph",
            "frames", "end_reason", "laps", "off_track", "track")
    assert all(k in a for k in keys), sorted(a)
    assert {k: a[k] for k in keys} == {k: b[k] for k in keys}
    assert a["track"] == "seed7"
    # without --sim-out the top-down picture lands in the run folder, beside summary.json
    png = Path(a["png"])
    assert png.parent == Path(a["run_dir"]) and png.stat().st_size > 10_000


def test_realtime_clock_moves_while_the_server_thinks(server):
    r = drive_session("127.0.0.1", server.port, duration_s=1.5, realtime=True)
    assert r["clock"] == "realtime"
    # the world followed the wall clock, so it cannot have run ahead of it (lockstep would have
    # done the 1.5 s in the ~30 replies' worth of server time, far less than 1.5 s of wall time)
    assert r["run_time_s"] == pytest.approx(1.5, abs=0.02) or r["off_track"]
    assert r["wall_time_s"] >= r["run_time_s"] - 0.02
    # and telemetry went out at most once per rendered 60 Hz frame
    assert r["replies"] <= r["run_time_s"] * 61 + 2


def test_unreachable_server_fails_clearly():
    with pytest.raises(ConnectionError):
        drive_session("127.0.0.1", 1, duration_s=1.0, connect_timeout_s=1.0)


def test_stand_alone_server_with_fixed_control_step_is_deterministic(tmp_path):
    """`python -m drive_server --control-dt-s 0.05` (as benchmarks/table2.py runs it) + the
    lockstep simulator as a separate client: two runs give the same metrics, whatever the load."""
    from drive_server.sim import LOCKSTEP_DT_S

    model = _random_checkpoint(tmp_path / "random.pt")
    srv = start_drive_server(model, tmp_path / "runs", "--control-dt-s", str(LOCKSTEP_DT_S))
    try:
        runs = [drive_session("127.0.0.1", srv.port, duration_s=3.0, seed=7) for _ in range(2)]
    finally:
        srv.stop()
    keys = ("run_time_s", "distance_m", "mean_abs_cte_m", "max_abs_cte_m", "mean_speed_mph", "end_reason")
    assert runs[0]["distance_m"] > 1.0            # the controller's throttle moved the car
    assert {k: runs[0][k] for k in keys} == {k: runs[1][k] for k in keys}
