"""Start-up, shutdown and run logs of `python -m drive_server` as a real process."""
from __future__ import annotations

import json
import signal
import socket

import pytest
import torch

from drive_server import protocol
from drive_server.replay import load_frames, replay
from drive_server.runlog import CSV_COLUMNS, read_rows
from drive_server.simclient import SimulatorClient

from conftest import start_server, run_cli, wait_for


class _RunsCode:
    """Unpickling this object would call open(MARKER, 'w') and write to it."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def test_checkpoint_that_would_run_code_is_refused(tmp_path, checkpoint_path):
    marker = tmp_path / "MARKER"
    evil = tmp_path / "evil.pt"
    payload = torch.load(checkpoint_path, weights_only=True)
    payload["provenance"] = {"note": _RunsCode(marker)}
    torch.save(payload, evil)
    res = run_cli("-m", "drive_server", "--model", str(evil), "--port", "0", "--log-dir", str(tmp_path / "runs"))
    assert res.returncode == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "not a safe checkpoint" in err[0] and "refused" in err[0], res.stderr
    assert "Traceback" not in res.stderr
    assert "\x1b" not in res.stderr, repr(res.stderr)      # torch's message has terminal colour codes
    assert not marker.exists()
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").iterdir())
    # control: the file really runs code under a plain (unsafe) torch.load
    res = run_cli("-c", f"import torch; torch.load({str(evil)!r}, weights_only=False)")
    assert marker.read_text() == "pwned", res.stderr


@pytest.mark.parametrize("make, message", [
    (lambda p: p / "missing.pt", "checkpoint not found"),
    (lambda p: (p / "junk.pt").write_bytes(b"not a checkpoint at all") and p / "junk.pt", "checkpoint"),
    (lambda p: (p / "tiny.pt").write_bytes(b"junk") and p / "tiny.pt", "not a readable checkpoint"),
])
def test_bad_model_file_is_one_clear_line(tmp_path, make, message):
    res = run_cli("-m", "drive_server", "--model", str(make(tmp_path)), "--port", "0")
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and message in res.stderr and "Traceback" not in res.stderr


def test_port_in_use_is_one_clear_line(tmp_path, checkpoint_path):
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen(1)
    port = blocker.getsockname()[1]
    try:
        res = run_cli("-m", "drive_server", "--model", str(checkpoint_path), "--port", str(port),
                      "--log-dir", str(tmp_path), "--runtime", "torch")
    finally:
        blocker.close()
    assert res.returncode == 2
    assert "in use" in res.stderr and str(port) in res.stderr and "Traceback" not in res.stderr


def test_sigterm_closes_the_run_cleanly_and_frames_replay(tmp_path, checkpoint_path, fixture_frames,
                                                          offline_predictions):
    srv = start_server(checkpoint_path, tmp_path / "runs", "--record-frames")
    try:
        sim = SimulatorClient(srv.host, srv.port, timeout_s=10).connect()
        n = 15
        for i in range(n):
            sim.send_telemetry(protocol.format_telemetry(0.0, 0.1, 3.0 + i * 0.1, fixture_frames[i]))
            assert sim.receive_command()[0] == "steer"
        run_dir = wait_for(srv.run_dirs, what="run folder")[0]
        assert not (run_dir / "summary.json").exists()       # still connected
        rc = srv.stop(signal.SIGTERM)                          # while the simulator is connected
        sim.close()
    finally:
        srv.stop(signal.SIGKILL)
    assert rc == 0, srv.stderr_text()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == n and summary["end_reason"] == "server stopped (SIGTERM)"
    assert summary["latency_ms"]["p99"] is not None and summary["record_frames"] is True
    lines = (run_dir / "telemetry.csv").read_text().splitlines()
    assert len(lines) == n + 1 and lines[0] == ",".join(CSV_COLUMNS)
    assert all(line.count(",") == len(CSV_COLUMNS) - 1 for line in lines)   # complete rows only
    rows = read_rows(run_dir)
    for i, row in enumerate(rows):
        assert (run_dir / row["frame_file"]).read_bytes() == fixture_frames[i]  # JPEG kept as received

    # the run folder replays against a fresh server: same model -> same steering
    frames = load_frames(run_dir)
    assert len(frames) == n
    srv2 = start_server(checkpoint_path, tmp_path / "runs2")
    try:
        res = replay(frames, srv2.host, srv2.port, timeout_s=10)
    finally:
        srv2.stop()
    assert res.replies == n and res.steering_error()["max_abs"] < 1e-5
    assert res.predicted_steering == pytest.approx(offline_predictions[:n], abs=1e-5)


def test_builtin_simulator_run_merges_metrics(tmp_path, checkpoint_path):
    pytest.importorskip("drive_server.sim.session", reason="the built-in simulator is not written yet")
    res = run_cli("-m", "drive_server", "--model", str(checkpoint_path), "--simulator", "builtin",
                  "--duration", "3", "--seed", "1", "--log-dir", str(tmp_path / "runs"), "--log-level", "WARNING",
                  timeout_s=240)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    for key in ("run_time_s", "off_track", "end_reason", "frames", "distance_m", "latency_ms", "track", "seed"):
        assert key in summary, key
    assert summary["frames"] > 0 and summary["seed"] == 1
    run_dirs = [d for d in (tmp_path / "runs").iterdir() if d.is_dir()]
    assert len(run_dirs) == 1
    on_disk = json.loads((run_dirs[0] / "summary.json").read_text())
    assert on_disk["off_track"] == summary["off_track"] and on_disk["latency_ms"]["p50"] is not None
