"""The replay client (python -m drive_server.replay) against a real server."""
from __future__ import annotations

import json

from drive_server.replay import load_frames

from conftest import FIXTURES, run_cli


def test_replay_cli_prints_latency_and_steering_error(server, tmp_path):
    out = tmp_path / "replay.json"
    res = run_cli("-m", "drive_server.replay", str(FIXTURES / "lake_a_40"), "--host", server.host,
                  "--port", str(server.port), "--json", str(out), timeout_s=120)
    assert res.returncode == 0, res.stderr
    assert "p50" in res.stdout and "p99" in res.stdout and "steering vs recorded" in res.stdout
    data = json.loads(out.read_text())
    n = len(load_frames(FIXTURES / "lake_a_40"))
    assert data["replies"] == data["frames_sent"] == n
    assert data["round_trip_ms"]["p50"] > 0
    assert data["steering_error"]["frames"] == n and data["steering_error"]["mae"] > 0


def test_replay_two_chains_and_decimal_comma(server):
    res = run_cli("-m", "drive_server.replay", str(FIXTURES / "jungle_a_20"), "--port", str(server.port),
                  "--chains", "2", "--decimal-comma", "--json", "-")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout[res.stdout.index("{"):])
    assert data["replies"] == data["frames_sent"] == data["steer_replies"] > 0


def test_replay_reports_a_missing_server(tmp_path):
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    res = run_cli("-m", "drive_server.replay", str(FIXTURES / "lake_w_10"), "--port", str(port), "--timeout-s", "2")
    assert res.returncode == 2 and "cannot open" in res.stderr and "Traceback" not in res.stderr


def test_load_frames_reads_windows_paths_of_recordings():
    frames = load_frames(FIXTURES / "lake_w_10")
    assert frames and all(f.jpeg[:2] == b"\xff\xd8" for f in frames)
    assert all(-1 <= f.recorded_steering <= 1 for f in frames)
