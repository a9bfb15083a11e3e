"""The table of frame faults (drive_server.faults) drives what the server does and reports.

Each kind has a name, a message, a safe action and a pacing flag; the frame path answers each
check's failure by its kind, the rate limit follows the flag, and the stats, the run log and the
report count by the kind (old run folders without the `fault` column by their error text).
"""
from __future__ import annotations

import csv
import dataclasses
from types import SimpleNamespace

import pytest

from drive_server import faults, pipeline, protocol
from drive_server.faults import BAD_PACKET, IMAGE, INTERNAL, KINDS, MODEL, PROTOCOL, SEND, SafeAction
from drive_server.pipeline import FrameHandler
from drive_server.reporting.rundata import load_run
from drive_server.runlog import CSV_COLUMNS, RunLog
from drive_server.server import DriveServer
from models.core.pilot import Prediction
from models.core.preprocess import ImageDecodeError, PreprocessSpec

JPEG = b"\xff\xd8 stand-in \xff\xd9"


class StandInPilot:
    checkpoint = SimpleNamespace(path="stand-in.pt")
    arch, runtime, device = "laksnet", "onnx", "cpu"
    spec = PreprocessSpec()

    def __init__(self, raises: Exception | None = None):
        self.raises = raises

    def predict_jpeg(self, jpeg: bytes) -> Prediction:
        if self.raises is not None:
            raise self.raises
        return Prediction(steering=-0.5, raw_steering=-0.5, decode_ms=0.1, preprocess_ms=0.1, inference_ms=0.1)


def telemetry(speed: str = "5.0000") -> dict:
    return {**protocol.format_telemetry(0.0, 0.0, 0.0, JPEG), "speed": speed}


def test_every_kind_has_a_name_a_message_an_action_and_a_pacing_flag():
    assert set(KINDS) == {"protocol", "bad packet", "image", "model", "internal", "send"}
    for name, kind in KINDS.items():
        assert kind.name == name and isinstance(kind.action, SafeAction) and isinstance(kind.paces, bool)
        assert kind.meaning
        # the text users see starts with the kind: old readers of run folders keep working
        assert kind.message("details here") == f"{name}: details here"
        assert faults.kind_of_legacy_error(kind.message("x: y")) == name
    # every fault the frame path answers gets the safe reply; a failed send has nothing to send
    assert {k.name for k in KINDS.values() if k.action is SafeAction.STRAIGHT_COAST} == {
        "protocol", "bad packet", "image", "model", "internal"}
    assert SEND.action is SafeAction.NONE and not SEND.paces


@pytest.mark.parametrize("pilot_raises, args, kind, speed_known", [
    (None, (telemetry(), telemetry()), PROTOCOL, False),                 # two payloads
    (None, ({**telemetry(), "throttle": "nan"},), PROTOCOL, True),       # a bad field, the speed still read
    (ImageDecodeError("empty image"), (telemetry(),), IMAGE, True),
    (FloatingPointError("model output is not finite: nan"), (telemetry(),), MODEL, True),
    (RuntimeError("boom"), (telemetry(),), INTERNAL, False),
])
def test_each_check_is_answered_by_its_kinds_safe_action(pilot_raises, args, kind, speed_known):
    h = FrameHandler(StandInPilot(pilot_raises), target_speed_mph=10.0)
    conn = h.new_connection(now_s=0.0)
    rec = h.handle(conn, args, now_s=0.0).record
    assert rec.fault is kind and rec.error.startswith(kind.name + ": ")
    assert rec.sent_steering == 0.0 and rec.sent_throttle <= 0.0      # straight wheel, never accelerate
    assert (rec.speed_mph == 5.0) is speed_known


def test_a_bad_packet_is_its_own_kind():
    h = FrameHandler(StandInPilot())
    rec = h.handle_unparseable(h.new_connection(now_s=0.0), "ValueError: broken", now_s=0.0).record
    assert (rec.fault, rec.error) == (BAD_PACKET, "bad packet: ValueError: broken")


def make_server(tmp_path, pilot=None) -> tuple[DriveServer, list, list]:
    server = DriveServer(pilot or StandInPilot(), log_dir=tmp_path, fixed_dt_s=0.05)
    sent, paced = [], []
    server.sio.emit = lambda event, payload, room=None: sent.append((room, event, payload))
    server.sio.pace_bad_packet = paced.append
    return server, sent, paced


def test_a_kind_that_counts_toward_the_rate_limit_paces_the_connection(tmp_path, monkeypatch):
    server, sent, paced = make_server(tmp_path)
    server.on_websocket_open("a", {})
    server.on_telemetry("a", telemetry())
    assert paced == []                                  # a good, cheap frame is not paced
    server.on_telemetry("a", "not an object")           # protocol: paces
    assert paced == ["a"]
    # the same fault with the table saying it does not count: answered alike, not paced
    monkeypatch.setattr(pipeline, "PROTOCOL", dataclasses.replace(PROTOCOL, paces=False))
    server.on_telemetry("a", "not an object")
    assert paced == ["a"] and len(sent) == 3 and sent[-1][1] == "steer"
    server.close_all("test over")


def test_an_unparseable_telemetry_is_paced_once_by_its_kind_and_other_packets_by_the_transport(tmp_path):
    server, sent, paced = make_server(tmp_path)
    server.on_websocket_open("a", {})
    server.sio._refuse("a", '2["telemetry",{"speed":', "ValueError: cut")      # names telemetry
    assert paced == ["a"] and sent[-1] == ("a", "steer", {"steering_angle": "0.000000", "throttle": "0.000000"})
    server.sio._refuse("a", '2["other",{', "ValueError: cut")                   # not a frame: no reply
    assert paced == ["a", "a"] and len(sent) == 1
    server.close_all("test over")
    rows = list(csv.DictReader((server.closed_runs[0] / "telemetry.csv").open()))
    assert [(r["fault"], r["error"]) for r in rows] == [("bad packet", "bad packet: ValueError: cut")]


def test_a_failed_send_is_a_send_fault_in_the_row(tmp_path):
    server, sent, paced = make_server(tmp_path)
    server.on_websocket_open("a", {})

    def refuse(event, payload, room=None):
        raise BrokenPipeError("broken pipe")
    server.sio.emit = refuse
    server.on_telemetry("a", "not an object")          # a protocol fault whose reply then fails
    server.close_all("test over")
    row = next(csv.DictReader((server.closed_runs[0] / "telemetry.csv").open()))
    assert row["fault"] == "send" and row["error"].startswith("send: broken pipe; protocol: ")
    assert paced == ["a"]                               # paced by the frame's own fault


def test_the_report_counts_faults_by_kind_from_a_run_folder_old_or_new(tmp_path):
    h = FrameHandler(StandInPilot())
    conn = h.new_connection(now_s=0.0)
    log = RunLog(tmp_path / "runs", conn.stats, meta={"model": "stand-in.pt"})

    def write(reply):               # as the server does: counted in the run's RunStats, then written
        conn.stats.add(reply.record)
        log.write(reply.record)
    write(h.handle(conn, (telemetry(),), now_s=0.0))
    write(h.handle(conn, ("not an object",), now_s=0.05))
    write(h.handle(conn, (telemetry(), telemetry()), now_s=0.1))
    write(h.handle_unparseable(conn, "ValueError: x", now_s=0.15))
    h.pilot = StandInPilot(ImageDecodeError("empty image"))
    write(h.handle(conn, (telemetry(),), now_s=0.2))
    summary = log.close()
    want = {"protocol": 2, "bad packet": 1, "image": 1}
    assert summary["error_kinds"] == want
    run = load_run(log.dir)
    assert run.error_kinds() == want and run.stats()["errors"] == 4 and not run.missing_columns

    # a run folder written before the `fault` column: the same counts, and no column reported missing
    lines = (log.dir / "telemetry.csv").read_text().splitlines()
    assert lines[0] == ",".join(CSV_COLUMNS) and CSV_COLUMNS[-1] == "fault"
    old = [line.rsplit(",", 1)[0] for line in lines]
    (log.dir / "telemetry.csv").write_text("\n".join(old) + "\n")
    old_run = load_run(log.dir)
    assert "fault" not in old_run.header and old_run.error_kinds() == want
    assert not old_run.missing_columns and not any("fault" in n for n in old_run.notes)
