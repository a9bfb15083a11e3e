"""Run statistics (drive_server.stats) and the run folder (drive_server.runlog), in-process."""
from __future__ import annotations

import json
import threading

import pytest

from drive_server.faults import IMAGE
from drive_server.runlog import CSV_COLUMNS, SIMULATOR_SUMMARY_KEYS, FrameRecord, RunLog, merge_simulator_metrics, read_rows
from drive_server.stats import RunStats, StuckDetector

#: every summary.json key the README and docs/server.md promise (a report reads run folders by them)
DOCUMENTED_SUMMARY_KEYS = {
    "frames", "steer_frames", "manual_frames", "errors", "error_kinds", "duration_s", "distance_m",
    "mean_speed_mph", "max_speed_mph", "latency_ms", "stage_ms_p50", "run_time_s", "end_reason", "stuck",
    "model", "runtime", "device", "target_speed_mph", "record_frames", "run_dir", "started_at",
}
DOCUMENTED_SIMULATOR_KEYS = {"run_time_s", "off_track", "laps", "mean_abs_cte_m", "max_abs_cte_m",
                             "autonomy_pct", "track", "png"}


def new_log(tmp_path, **kwargs) -> RunLog:
    return RunLog(tmp_path, RunStats(), **kwargs)


def write(log: RunLog, rec: FrameRecord) -> None:
    """As the server does: count the frame in the run's RunStats, then the run log writes its row."""
    log.stats.add(rec)
    log.write(rec)


def test_stuck_car_ends_the_run(tmp_path):
    """Speed stays ~0 with throttle applied for > 5 s: run_time_s stops counting, end_reason says why."""
    log = new_log(tmp_path)
    t = 0.0
    for i in range(100):                     # 5 s at 10 mph, then 10 s stuck at full throttle
        moving = i < 50
        write(log, FrameRecord(time_s=t, event="steer", speed_mph=10.0 if moving else 0.1,
                               sent_steering=0.0, sent_throttle=0.3 if moving else 1.0, latency_ms=1.0))
        t += 0.1 if moving else 0.2
    summary = log.close()
    assert summary["stuck"] and summary["end_reason"].startswith("stuck")
    assert summary["run_time_s"] == pytest.approx(5.0, abs=0.11)
    assert summary["duration_s"] > 14
    assert summary["distance_m"] == pytest.approx(5.0 * 10 * 0.44704, rel=0.05)


def test_stuck_detector_needs_throttle_and_time():
    d = StuckDetector()
    assert not any(d.add(t * 0.5, 0.0, 0.0) for t in range(40))       # parked, no throttle: not stuck
    assert not any(d.add(20 + t * 0.5, 0.0, 1.0) for t in range(10))  # 4.5 s of trying
    assert d.add(25.0, 0.0, 1.0) and d.stuck_at_s == 20.0
    assert not d.add(26.0, 0.0, 1.0)                                   # said once


def test_summary_has_every_documented_key_and_one_row_per_frame(tmp_path):
    log = new_log(tmp_path, meta={"model": "m.pt", "runtime": "onnx", "device": "cpu", "target_speed_mph": 10.0})
    write(log, FrameRecord(time_s=0.0, event="steer", speed_mph=5.0, sent_steering=0.1, sent_throttle=0.5,
                           latency_ms=2.0, decode_ms=0.3, preprocess_ms=0.2, inference_ms=0.5))
    write(log, FrameRecord(time_s=0.05, event="manual", latency_ms=1.0))
    write(log, FrameRecord(time_s=0.1, event="steer", speed_mph=5.0, sent_steering=0.0, sent_throttle=0.0,
                           error=IMAGE.message("empty image"), fault=IMAGE, latency_ms=3.0))
    summary = log.close()
    assert DOCUMENTED_SUMMARY_KEYS <= set(summary)
    assert (summary["frames"], summary["steer_frames"], summary["manual_frames"]) == (3, 2, 1)
    assert summary["errors"] == 1 and summary["error_kinds"] == {"image": 1}
    assert summary["latency_ms"]["p50"] == 2.0 and summary["stage_ms_p50"]["decode"] == 0.3
    assert json.loads((log.dir / "summary.json").read_text()) == summary
    assert (log.dir / "telemetry.csv").read_text().splitlines()[0] == ",".join(CSV_COLUMNS)
    assert [r["event"] for r in read_rows(log.dir)] == ["steer", "manual", "steer"]


def test_simulator_metrics_merge_by_explicit_keys(tmp_path):
    log = new_log(tmp_path)
    write(log, FrameRecord(time_s=0.0, event="steer", speed_mph=10.0, sent_throttle=0.3))
    write(log, FrameRecord(time_s=1.0, event="steer", speed_mph=10.0, sent_throttle=0.3))
    server = log.close()
    sim = {"run_time_s": 0.9, "off_track": True, "laps": 0, "mean_abs_cte_m": 0.2, "max_abs_cte_m": 1.1,
           "autonomy_pct": 100.0, "track": "lake", "png": "x.png", "distance_m": 4.4, "frames": 3,
           "end_reason": "off_track", "mean_speed_mph": 9.9, "something_new": 1}
    merged = merge_simulator_metrics(log.dir, sim)
    assert DOCUMENTED_SIMULATOR_KEYS <= set(merged) and DOCUMENTED_SUMMARY_KEYS - {"model", "runtime", "device",
                                                                                 "target_speed_mph"} <= set(merged)
    assert merged["distance_m"] == server["distance_m"] and merged["track_distance_m"] == 4.4
    assert merged["frames"] == 2 and merged["telemetry_sent"] == 3
    assert merged["mean_speed_mph"] == server["mean_speed_mph"]      # the server's; the sim's is not listed
    assert (merged["run_time_s"], merged["end_reason"]) == (0.9, "off_track")
    assert "something_new" not in merged and not any(k.startswith("server_") for k in merged)
    assert set(SIMULATOR_SUMMARY_KEYS.values()).isdisjoint(set(server) - {"run_time_s", "end_reason"})


def test_snapshot_is_consistent_while_another_thread_adds():
    stats = RunStats()
    stop = threading.Event()
    seen = []

    def reader():
        while not stop.is_set():
            snap = stats.snapshot()
            seen.append(snap["steer_replies"] + snap["manual_replies"] == snap["telemetry_total"])

    t = threading.Thread(target=reader)
    t.start()
    for i in range(20_000):
        stats.add(FrameRecord(time_s=i * 0.05, event="manual" if i % 3 else "steer", speed_mph=5.0,
                              sent_throttle=0.2, latency_ms=1.0))
    stop.set()
    t.join()
    assert seen and all(seen) and stats.snapshot()["telemetry_total"] == 20_000
    assert stats.summary("disconnected")["frames"] == 20_000


def test_server_totals_keep_bounded_memory():
    totals = RunStats(keep_all=False)
    for i in range(3000):
        totals.add(FrameRecord(time_s=float(i), event="steer", speed_mph=1.0, latency_ms=float(i)))
    assert totals.latencies_ms == [] and len(totals.recent_latency_ms) == 1000
    assert totals.snapshot()["latency_ms_p50_recent"] == pytest.approx(2499.5)


def test_unrounded_percentiles_print_the_right_last_digit():
    """The run report prints latencies to 2 decimals: rounding to 4 first would print 2.605049 ms
    as 2.60 (2.6050 is 2.60499... in binary); the report asks for unrounded values and prints 2.61."""
    from drive_server.stats import percentiles

    assert f"{percentiles([2.605049], decimals=None)['p50']:.2f}" == "2.61" == f"{2.605049:.2f}"
    assert f"{percentiles([2.605049])['p50']:.2f}" == "2.60"
    assert percentiles([1.23456789])["p50"] == 1.2346           # the JSON summaries keep 4 decimals
