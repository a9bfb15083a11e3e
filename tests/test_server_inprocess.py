"""DriveServer's connection lifecycle in-process: no socket, a stand-in pilot, emit() recorded.

What a connection gets (one run folder, one reply per telemetry to that sid only, a summary at
the end) without starting a process; tests/test_server.py checks the same over the real wire.
"""
from __future__ import annotations

import json
from types import SimpleNamespace

from drive_server import protocol
from drive_server.runlog import read_rows
from drive_server.server import DriveServer
from models.core.pilot import Prediction
from models.core.preprocess import PreprocessSpec

JPEG = b"\xff\xd8 stand-in \xff\xd9"


class StandInPilot:
    checkpoint = SimpleNamespace(path="stand-in.pt")
    arch, runtime, device = "laksnet", "onnx", "cpu"
    spec = PreprocessSpec()          # what the dashboard renders model inputs with

    def predict_jpeg(self, jpeg: bytes) -> Prediction:
        return Prediction(steering=-0.5, raw_steering=-0.5, decode_ms=0.1, preprocess_ms=0.1, inference_ms=0.1)


def make_server(tmp_path) -> tuple[DriveServer, list]:
    server = DriveServer(StandInPilot(), log_dir=tmp_path, fixed_dt_s=0.05)
    sent = []
    server.sio.emit = lambda event, payload, room=None: sent.append((room, event, payload))
    return server, sent


def telemetry(speed: str = "5.0000") -> dict:
    return {**protocol.format_telemetry(0.0, 0.0, 0.0, JPEG), "speed": speed}


def test_one_reply_per_telemetry_to_the_asking_sid_and_one_run_folder(tmp_path):
    server, sent = make_server(tmp_path)
    server.on_websocket_open("a", {"REMOTE_ADDR": "127.0.0.1", "REMOTE_PORT": 5})
    server.on_websocket_open("b", {})
    server.on_telemetry("a", telemetry())
    server.on_telemetry("b", {})
    server.answer_broken_packet("a", "ValueError: x")
    server.on_telemetry("a", "not an object")
    assert sent == [
        ("a", "steer", {"steering_angle": "-0.500000", "throttle": "0.510000"}),   # 0.5 + 0.04 * 5 * 0.05
        ("b", "manual", {}),
        ("a", "steer", {"steering_angle": "0.000000", "throttle": "0.000000"}),
        ("a", "steer", {"steering_angle": "0.000000", "throttle": "0.000000"}),
    ]
    status = server.status_snapshot()
    assert (status["telemetry_total"], status["errors_total"], status["connected_clients"]) == (4, 2, 2)
    run_a = server.connections["a"].runlog.dir
    server.on_disconnect("a")
    summary = json.loads((run_a / "summary.json").read_text())
    assert (summary["frames"], summary["errors"], summary["end_reason"]) == (3, 2, "disconnected")
    assert [r["time_s"] for r in read_rows(run_a)] == ["0.0", "0.05", "0.1"]
    assert len([d for d in tmp_path.iterdir() if d.is_dir()]) == 2
    server.close_all("server stopped (test)")
    assert not server.connections and len(server.closed_runs) == 2


def test_a_second_connect_of_the_same_sid_keeps_its_run(tmp_path):
    server, _ = make_server(tmp_path)
    server.on_connect("a", {})              # the engine handshake: no WebSocket yet, no run log
    assert "a" not in server.connections and not list(tmp_path.iterdir())
    server.on_websocket_open("a", {})       # the WebSocket is up: the connection begins,
    assert not list(tmp_path.iterdir())     # its run log with its first telemetry
    server.on_telemetry("a", {})
    first = server.connections["a"]
    server.on_connect("a", {})              # a client that does send CONNECT
    assert server.connections["a"] is first and len(list(tmp_path.iterdir())) == 1
