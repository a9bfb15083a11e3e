"""Issue 10: shutdown without loss, checkpoints that load but cannot drive, binding beyond
loopback. In-process where a real process adds nothing, real processes for exit statuses."""
from __future__ import annotations

import json
import signal
import threading
import time

import eventlet
import pytest
import torch

from drive_server import protocol
from drive_server.httpguard import OriginGuard
from drive_server.runlog import read_rows
from drive_server.simclient import SimulatorClient
from models.core.checkpoint import CheckpointError, read_checkpoint_dict
from models.core.pilot import Pilot

from conftest import run_cli, start_server
from test_server_inprocess import make_server, telemetry


# ---------------------------------------------------------------------------- shutdown
def test_a_frame_answered_while_the_logs_close_is_in_its_run_log(tmp_path):
    server, sent = make_server(tmp_path)
    server.on_websocket_open("a", {})
    gt = eventlet.spawn(server.on_telemetry, "a", telemetry())
    eventlet.sleep(0)                       # the frame is answered and yields for its reply to go out
    assert len(sent) == 1
    server.close_all("server stopped (SIGTERM)")      # meanwhile the server stops
    gt.wait()
    run = server.closed_runs[0]
    assert len(read_rows(run)) == 1                    # the answered frame is in its run log
    assert json.loads((run / "summary.json").read_text())["frames"] == 1
    server.on_telemetry("a", telemetry())               # a frame after the logs closed ...
    server.answer_broken_packet("a", "x")
    server.on_websocket_open("b", {})
    assert len(sent) == 1                               # ... is not answered (it could be logged nowhere)
    assert [d for d in tmp_path.iterdir() if d.is_dir()] == [run]   # and opens no second run folder


def test_sigterm_while_streaming_loses_no_answered_frame(tmp_path, checkpoint_path, fixture_frames):
    log_dir = tmp_path / "runs"
    sp = start_server(checkpoint_path, log_dir)
    replies = []
    done = threading.Event()

    def stream():
        try:
            with SimulatorClient(sp.host, sp.port, timeout_s=20) as sim:
                sim.send_telemetry(protocol.format_telemetry(0, 0, 1, fixture_frames[0]))
                sim.send_telemetry(protocol.format_telemetry(0, 0, 1, fixture_frames[1]))   # two chains
                i = 0
                while True:
                    replies.append(sim.receive_command())
                    i += 1
                    sim.send_telemetry(protocol.format_telemetry(0, 0, 1, fixture_frames[i % len(fixture_frames)]))
        except (ConnectionError, TimeoutError, OSError):
            pass
        finally:
            done.set()

    threading.Thread(target=stream, daemon=True).start()
    deadline = time.monotonic() + 60
    while len(replies) < 100 and time.monotonic() < deadline and not done.is_set():
        time.sleep(0.01)
    assert len(replies) >= 100
    assert sp.stop(signal.SIGTERM) == 0
    assert done.wait(30)
    runs = sp.run_dirs()
    assert len(runs) == 1, runs                      # no second run folder after the logs closed
    summary = json.loads((runs[0] / "summary.json").read_text())
    rows = read_rows(runs[0])
    assert summary["frames"] == len(rows)
    # every reply the client got is in the log; at most the two in flight were sent and not read
    assert len(replies) <= len(rows) <= len(replies) + 2, (len(replies), len(rows))
    assert "Traceback" not in sp.stderr_text(), sp.stderr_text()[-2000:]


# ---------------------------------------------------------------------------- checkpoints
def _rewrite(src, dst, change):
    payload = read_checkpoint_dict(src)
    change(payload)
    torch.save(payload, dst)
    return dst


def _nan_all(p):
    for v in p["state_dict"].values():
        if v.is_floating_point():
            v.fill_(float("nan"))


def _nan_few(p):
    name = next(k for k, v in p["state_dict"].items() if v.is_floating_point() and v.numel() > 100)
    p["state_dict"][name].view(-1)[17] = float("nan")


def _std_zero(p):
    p["preprocess"]["std"] = [0.0, 0.0, 0.0]


def _resize_1x1(p):
    p["preprocess"]["resize_height"] = p["preprocess"]["resize_width"] = 1


def _shape(p):
    name = next(k for k, v in p["state_dict"].items() if v.ndim == 4)
    p["state_dict"][name] = torch.zeros(3, 3, 3, 3)


def _keys(p):
    p["state_dict"]["extra.weight"] = torch.zeros(2)
    del p["state_dict"][next(iter(p["state_dict"]))]


def _weights_path(p, target=None):
    p["arch_args"] = {"weights_path": str(target)}


@pytest.mark.parametrize("change, message", [
    (_nan_all, "NaN or infinite"), (_nan_few, "NaN or infinite"), (_std_zero, "std"),
    (_resize_1x1, "1x1 model input"), (_shape, "wrong shape"), (_keys, "unexpected 'extra.weight'"),
])
def test_checkpoints_that_cannot_drive_are_refused_naming_the_problem(tmp_path, checkpoint_path, change, message):
    bad = _rewrite(checkpoint_path, tmp_path / "bad.pt", change)
    with pytest.raises(CheckpointError) as err:
        Pilot(bad, device="cpu", runtime="torch")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_checkpoint_that_names_a_file_is_refused_without_opening_it(tmp_path, checkpoint_path, monkeypatch):
    target = tmp_path / "imagenet.pth"
    torch.save({}, target)
    bad = _rewrite(checkpoint_path, tmp_path / "bad.pt", lambda p: _weights_path(p, target))
    opened = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda f, *a, **k: opened.append(str(f)) or real_load(f, *a, **k))
    with pytest.raises(CheckpointError) as err:
        Pilot(bad, device="cpu", runtime="torch")
    assert "weights_path" in str(err.value) and "refused" in str(err.value)
    assert str(target) not in opened


@pytest.mark.parametrize("change", [_nan_few, _resize_1x1])
def test_the_server_refuses_such_a_checkpoint_in_one_line_exit_2(tmp_path, checkpoint_path, change):
    bad = _rewrite(checkpoint_path, tmp_path / "bad.pt", change)
    res = run_cli("-m", "drive_server", "--model", str(bad), "--port", "0", "--log-dir", str(tmp_path / "runs"))
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr[-2000:]


# ---------------------------------------------------------------------------- beyond loopback
def _status_of(guard: OriginGuard, **headers) -> str:
    environ = {"REQUEST_METHOD": "GET", "PATH_INFO": "/status", "REMOTE_ADDR": "192.0.2.7"}
    environ.update({"HTTP_" + k.upper(): v for k, v in headers.items()})
    out = []
    guard(environ, lambda status, _headers: out.append(status))
    return out[0] if out else "200 OK"


def test_the_origin_rule_holds_on_every_interface():
    app = lambda environ, start_response: start_response("200 OK", []) or [b""]  # noqa: E731
    for bound in ("0.0.0.0", "::", "192.0.2.1"):
        guard = OriginGuard(app, allowed_origins=("http://dash.example:8080",), bound_host=bound)
        assert _status_of(guard, host="192.0.2.1:4567") == "200 OK"                    # the simulator (no Origin)
        assert _status_of(guard, host="127.0.0.1:4567", origin="http://localhost:4567") == "200 OK"
        assert _status_of(guard, host="192.0.2.1:4567", origin="http://dash.example:8080") == "200 OK"
        assert _status_of(guard, host="192.0.2.1:4567", origin="http://evil.example").startswith("403")
        assert _status_of(guard, host="192.0.2.1:4567", origin="null").startswith("403")
        assert _status_of(guard, host="evil.example", origin="http://evil.example").startswith("403")
        assert _status_of(guard, host="evil.example").startswith("403")             # DNS rebinding, no Origin
