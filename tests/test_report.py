"""python -m drive_server.report on real run folders made by the project's own tools.

Two real runs are made once per module: the built-in simulator driven by the shipped builtin
checkpoint (5 simulated seconds, --record-frames), and a real server answering a replay of the
lake fixture recording, plus a connection that sends broken frames (so that the run has errors).
Variants (older version, Ctrl-C, empty, hostile text) are copies of those folders, edited.
"""
from __future__ import annotations

import base64
import csv
import json
import re
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from drive_server import protocol
from drive_server.report import main as report_main
from drive_server.simclient import SimulatorClient

from conftest import FIXTURES, REPO, run_cli, start_server, wait_for

BUILTIN_CKPT = REPO / "checkpoints" / "laksnet-builtin.pt"
IMG_RE = re.compile(r"<img [^>]*src='data:image/(png|jpeg);base64,([A-Za-z0-9+/=]+)'")
EXTERNAL_RE = re.compile(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:)?//""", re.I)


def csv_rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "telemetry.csv", newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def images(page: str) -> list[tuple[str, bytes]]:
    return [(m.group(1), base64.b64decode(m.group(2))) for m in IMG_RE.finditer(page)]


def assert_self_contained(page: str) -> None:
    assert not EXTERNAL_RE.search(page), EXTERNAL_RE.search(page).group(0)
    assert "<script" not in page.lower() and "<link" not in page.lower()
    for kind, data in images(page):
        assert data[:4] == b"\x89PNG" if kind == "png" else data[:2] == b"\xff\xd8"


def report(*args: str) -> int:
    return report_main([str(a) for a in args])


@pytest.fixture(scope="module")
def builtin_run(tmp_path_factory) -> Path:
    log_dir = tmp_path_factory.mktemp("builtin-runs")
    res = run_cli("-m", "drive_server", "--model", str(BUILTIN_CKPT), "--simulator", "builtin", "--duration", "5",
                  "--record-frames", "--log-dir", str(log_dir), "--log-level", "WARNING", timeout_s=240)
    assert res.returncode == 0, res.stderr[-2000:]
    (run_dir,) = [d for d in log_dir.iterdir() if d.is_dir()]
    return run_dir


@pytest.fixture(scope="module")
def unity_runs(checkpoint_path, tmp_path_factory) -> tuple[Path, Path, Path]:
    """Three runs of one real server with --record-frames: a replay of the lake fixture recording,
    a short run with broken frames, and a run cut by killing the server (SIGKILL: no summary)."""
    log_dir = tmp_path_factory.mktemp("unity-runs")
    sp = start_server(checkpoint_path, log_dir, "--record-frames")
    try:
        res = run_cli("-m", "drive_server.replay", str(FIXTURES / "lake_a_40"), "--port", str(sp.port), timeout_s=120)
        assert res.returncode == 0, res.stderr
        replay_dir = wait_for(lambda: [d for d in sp.run_dirs() if (d / "summary.json").exists()],
                              what="the replay's summary")[0]
        jpeg = next((FIXTURES / "lake_a_40" / "IMG").glob("center_*.jpg")).read_bytes()
        good = protocol.format_telemetry(0.0, 0.2, 5.0, jpeg)
        with SimulatorClient(sp.host, sp.port, timeout_s=10) as sim:
            for i in range(12):
                if i in (3, 7):
                    sim.send_raw(protocol.encode_event("telemetry", {**good, "speed": "NaN"}))
                elif i == 9:
                    sim.send_raw(protocol.encode_event("telemetry", {**good, "image": good["image"][:400]}))
                else:
                    sim.send_telemetry(good)
                sim.receive_command()
        errors_dir = wait_for(lambda: [d for d in sp.run_dirs() if d != replay_dir and (d / "summary.json").exists()],
                              what="the second run's summary")[0]
        with SimulatorClient(sp.host, sp.port, timeout_s=10) as sim:
            for _ in range(8):
                sim.send_telemetry(protocol.format_telemetry(0.0, 0.3, 4.0, jpeg))
                sim.receive_command()
            sp.stop(signal.SIGKILL)                  # no handler runs: no summary.json
        (killed_dir,) = [d for d in sp.run_dirs() if d not in (replay_dir, errors_dir)]
    finally:
        sp.stop()
    return replay_dir, errors_dir, killed_dir


def test_builtin_run_report_has_every_plot_the_path_and_the_csv_numbers(builtin_run, tmp_path, capsys):
    out_json = tmp_path / "numbers.json"
    assert report(builtin_run, "--json", out_json) == 0
    page = (builtin_run / "report.html").read_text(encoding="utf-8")
    assert_self_contained(page)
    imgs = images(page)
    # steering, speed, throttle, latency, stages, cross-track error (no errors: no error plot)
    assert [k for k, _ in imgs].count("png") == 6 and [k for k, _ in imgs].count("jpeg") == 1
    rows = csv_rows(builtin_run)
    summary = json.loads((builtin_run / "summary.json").read_text())
    lat = np.array([float(r["latency_ms"]) for r in rows])
    assert f"<tr><th>frames</th><td>{len(rows)} " in page
    assert f"p50 {np.percentile(lat, 50):.2f} ms" in page and f"p99 {np.percentile(lat, 99):.2f} ms" in page
    assert "laksnet-builtin.pt" in page and "track lake" in page and "end reason" in page
    numbers = json.loads(out_json.read_text())["runs"][0]       # strict JSON (no NaN)
    assert numbers["csv"]["frames"] == len(rows) == summary["frames"]
    assert numbers["csv"]["latency_ms"]["p50"] == pytest.approx(summary["latency_ms"]["p50"], abs=1e-3)
    # the rebuilt cross-track error matches the simulator's own metrics, frame by frame verified
    assert numbers["cte"]["verified_frames"] == len(rows)
    assert numbers["cte"]["mean_abs_cte_m"] == pytest.approx(summary["mean_abs_cte_m"], abs=1e-4)
    assert numbers["cte"]["max_abs_cte_m"] == pytest.approx(summary["max_abs_cte_m"], abs=1e-4)
    assert numbers["notes"] == [] and "note:" not in capsys.readouterr().err


def test_video_of_a_recorded_builtin_run_has_every_frame_at_the_recorded_rate(builtin_run, tmp_path):
    import cv2

    out = tmp_path / "drive.mp4"
    assert report(builtin_run, "--out", tmp_path / "pages", "--video", out) == 0
    cap = cv2.VideoCapture(str(out))
    try:
        assert cap.isOpened()
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        fps = cap.get(cv2.CAP_PROP_FPS)
        decoded = 0
        ok, first = cap.read()
        while ok:
            decoded += 1
            ok, _ = cap.read()
    finally:
        cap.release()
    rows = csv_rows(builtin_run)
    assert n == decoded == len(rows)
    assert size == (640, 320) and fps == pytest.approx(20.0, abs=0.01)    # lockstep: 50 ms per frame
    assert first.std() > 10                                                # a picture, not a blank


def test_replayed_unity_runs_report_and_compare(unity_runs, tmp_path, capsys):
    replay_dir, errors_dir, _ = unity_runs
    out = tmp_path / "out"
    assert report(replay_dir, errors_dir, "--out", out) == 0
    printed = capsys.readouterr().out
    for name in (replay_dir.name, errors_dir.name):
        assert (out / f"{name}.html").is_file() and name in printed
    assert not (replay_dir / "report.html").exists()
    # the replay: steering, speed, throttle, latency, stages; no built-in simulator parts
    page = (out / f"{replay_dir.name}.html").read_text(encoding="utf-8")
    assert_self_contained(page)
    assert len(images(page)) == 5 and "Cross-track" not in page
    assert f"<tr><th>frames</th><td>{len(csv_rows(replay_dir))} " in page
    # the run with broken frames: error plot, the errors table with the server's reasons
    rows = csv_rows(errors_dir)
    bad = [r for r in rows if r["error"]]
    assert len(rows) == 12 and len(bad) == 3
    page = (out / f"{errors_dir.name}.html").read_text(encoding="utf-8")
    assert len(images(page)) == 6 and "<h2>Errors</h2>" in page
    assert "class='bad'>3</span>" in page
    for r in bad:
        assert f"<td>{__import__('html').escape(r['error'])}</td>" in page
    # the comparison: the same plots overlaid (stage medians as bars), a column per run
    cmp = (out / "compare.html").read_text(encoding="utf-8")
    assert_self_contained(cmp)
    assert len(images(cmp)) == 6 and replay_dir.name in cmp and errors_dir.name in cmp
    assert "Comparing 2 runs" in cmp


def test_video_of_a_replayed_run_flags_errors_and_keeps_a_frame_per_row(unity_runs, tmp_path):
    import cv2

    _, errors_dir, _ = unity_runs
    out = tmp_path / "v.mp4"
    assert report(errors_dir, "--out", tmp_path, "--video", out, "--video-scale", "1") == 0
    cap = cv2.VideoCapture(str(out))
    frames = []
    ok, img = cap.read()
    while ok:
        frames.append(img)
        ok, img = cap.read()
    cap.release()
    assert len(frames) == 12 and frames[0].shape == (160, 320, 3)
    # error frames carry a red border
    red = [float(f[:3, :, 2].mean()) - float(f[:3, :, 1].mean()) for f in frames]
    rows = csv_rows(errors_dir)
    for i, r in enumerate(rows):
        assert (red[i] > 100) == bool(r["error"]), (i, red[i], r["error"])


def test_hostile_text_from_a_run_folder_is_escaped(unity_runs, tmp_path):
    _, errors_dir, _ = unity_runs
    run = tmp_path / "hostile"
    shutil.copytree(errors_dir, run)
    rows = csv_rows(run)
    evil_file = "<img src=x onerror=alert(1)>"
    evil_error = '<script>alert("x")</script> $\\frac{1}{0}$: "quoted" & more'
    rows[2]["frame_file"] = evil_file
    rows[4]["frame_file"] = "../../../../../../etc/passwd"
    rows[5]["error"] = evil_error
    with open(run / "telemetry.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    summary = json.loads((run / "summary.json").read_text())
    summary["model"] = "<b>evil</b>.pt"
    (run / "summary.json").write_text(json.dumps(summary))
    assert report(run, "--video", tmp_path / "h.mp4") == 0
    page = (run / "report.html").read_text(encoding="utf-8")
    assert_self_contained(page)
    assert "<script>alert" not in page and "<b>evil" not in page and "onerror=alert(1)>" not in page
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;" in page and "&lt;b&gt;evil&lt;/b&gt;.pt" in page


def test_old_version_run_folder_missing_columns_is_reported_not_crashed_on(unity_runs, tmp_path, capsys):
    replay_dir, _, _ = unity_runs
    run = tmp_path / "old"
    run.mkdir()
    keep = ("frame", "time_s", "speed_mph", "sent_steering", "sent_throttle", "latency_ms")
    rows = csv_rows(replay_dir)
    with open(run / "telemetry.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(keep)
        w.writerows([[r[k] for k in keep] for r in rows])
    summary = json.loads((replay_dir / "summary.json").read_text())
    for key in ("run_time_s", "end_reason", "target_speed_mph", "model", "stage_ms_p50"):
        summary.pop(key, None)
    (run / "summary.json").write_text(json.dumps(summary))
    assert report(run, "--video", tmp_path / "old.mp4") == 2          # no frames were recorded back then
    err = capsys.readouterr().err
    assert "no column predicted_steering" in err and "p_term" in err and "frame_file" in err
    assert "Traceback" not in err
    page = (run / "report.html").read_text(encoding="utf-8")
    assert "(an older version of the server?)" in page and "predicted_steering" in page
    # steering (sent only), speed, throttle (without P/I), latency; no stage timings
    assert len(images(page)) == 4 and "no stage timings in telemetry.csv" in page


def test_run_cut_short_without_summary_and_with_a_cut_last_line(unity_runs, tmp_path, capsys):
    replay_dir, _, _ = unity_runs
    run = tmp_path / "cut"
    shutil.copytree(replay_dir, run)
    (run / "summary.json").unlink()
    text = (run / "telemetry.csv").read_text(encoding="utf-8")
    (run / "telemetry.csv").write_text(text[:-25], encoding="utf-8")   # the last line loses its end
    n = len(text.splitlines()) - 2                                      # header and the cut row
    assert report(run, "--json", tmp_path / "n.json") == 0
    err = capsys.readouterr().err
    assert "no summary.json" in err and "cut off" in err
    page = (run / "report.html").read_text(encoding="utf-8")
    assert f"<tr><th>frames</th><td>{n}" in page and "no summary.json" in page
    assert json.loads((tmp_path / "n.json").read_text())["runs"][0]["csv"]["frames"] == n


def test_a_server_killed_mid_run_still_gets_a_report(unity_runs):
    *_, run = unity_runs
    assert not (run / "summary.json").exists()
    n = len(csv_rows(run))
    assert n in (7, 8)               # the reply goes out before its row is logged: the kill may fall between
    res = run_cli("-m", "drive_server.report", str(run))
    assert res.returncode == 0, res.stderr
    assert "no summary.json" in res.stderr and "Traceback" not in res.stderr
    page = (run / "report.html").read_text(encoding="utf-8")
    assert f"<tr><th>frames</th><td>{n}; {n} JPEGs recorded" in page, re.findall("<tr><th>frames</th><td>[^<]*", page)
    assert "no summary.json</span> (run cut short?)" in page
    assert len(images(page)) == 5, [k for k, _ in images(page)]


def test_empty_runs_get_a_page(tmp_path):
    from drive_server.reporting.rundata import KNOWN_COLUMNS

    header_only, nothing = tmp_path / "header-only", tmp_path / "nothing"
    header_only.mkdir()
    nothing.mkdir()
    (header_only / "telemetry.csv").write_text(",".join(KNOWN_COLUMNS) + "\n")
    (nothing / "telemetry.csv").write_text("")
    assert report(header_only, nothing) == 0
    for run in (header_only, nothing):
        page = (run / "report.html").read_text(encoding="utf-8")
        assert "no frames" in page and not images(page)
    assert (header_only / "compare.html").is_file()


def test_bad_paths_are_one_line_and_exit_status_2(tmp_path, builtin_run):
    (tmp_path / "a-file").write_text("x")
    (tmp_path / "empty-dir").mkdir()
    for bad, says in ((tmp_path / "missing", "no such run folder"), (tmp_path / "a-file", "not a folder"),
                      (tmp_path / "empty-dir", "no telemetry.csv")):
        res = run_cli("-m", "drive_server.report", str(bad))
        assert res.returncode == 2 and says in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    # a good and a bad folder: nothing is written
    res = run_cli("-m", "drive_server.report", str(builtin_run), str(tmp_path / "missing"), "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and not (tmp_path / "o").exists()
