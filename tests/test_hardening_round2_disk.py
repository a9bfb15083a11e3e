"""Issue 18: the run log when the disk misbehaves, on real file systems (a small tmpfs, a
read-only bind mount; both need root, as CI has: skipped with the reason otherwise), and the
signals that must close it. Real server processes, real frames, the real Socket.IO stack."""
from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import subprocess
import urllib.request
from pathlib import Path

import pytest

from drive_server import protocol
from drive_server.runlog import CSV_COLUMNS, read_rows
from drive_server.simclient import SimulatorClient

from conftest import run_cli, start_server, wait_for


def _mount(*args: str) -> None:
    res = subprocess.run(["mount", *args], capture_output=True, text=True, timeout=30)
    if res.returncode != 0:
        pytest.skip(f"cannot mount ({' '.join(args)}): {res.stderr.strip() or res.returncode}; needs root")


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=30)


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs: a disk that fills up."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    _mount("-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt))
    yield mnt
    _umount(mnt)


def fill(disk: Path, leave_bytes: int) -> Path:
    """A filler file that leaves about leave_bytes free on disk."""
    st = os.statvfs(disk)
    free = st.f_bavail * st.f_frsize
    filler = disk / "filler"
    with open(filler, "ab") as f:
        f.write(b"\0" * max(0, free - leave_bytes))
    return filler


def status(sp) -> dict:
    return json.loads(urllib.request.urlopen(f"http://{sp.host}:{sp.port}/status", timeout=10).read())


def stream(sim, frames: list[bytes], n: int, start: int = 0) -> None:
    for i in range(start, start + n):
        sim.send_telemetry(protocol.format_telemetry(0.0, 0.2, 5.0, frames[i % len(frames)]))
        assert sim.receive_command()[0] == "steer"


def whole_rows(run_dir: Path) -> list[dict]:
    """telemetry.csv parsed strictly: it ends with a newline and every row has every column."""
    text = (run_dir / "telemetry.csv").read_bytes()
    assert text.endswith(b"\n"), text[-120:]
    rows = list(csv.reader(text.decode("utf-8").splitlines()))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert all(len(r) == len(CSV_COLUMNS) for r in rows[1:]), [r for r in rows[1:] if len(r) != len(CSV_COLUMNS)][:2]
    return read_rows(run_dir)


def test_a_full_disk_leaves_whole_rows_and_every_frame_counted(small_disk, checkpoint_path, fixture_frames):
    """The CSV never ends mid-row; rows the disk refused are written once it has room again,
    in order; /status shows the fault meanwhile; summary.json counts every frame."""
    sp = start_server(checkpoint_path, small_disk)
    try:
        filler = fill(small_disk, 70_000)          # ~250 rows of ~250 bytes, then full
        with SimulatorClient(sp.host, sp.port, timeout_s=20) as sim:
            stream(sim, fixture_frames, 400)
            snap = status(sp)
            assert snap["log_faults_total"] > 0 and "No space left" in snap["last_log_fault"], snap
            assert snap["errors_total"] == 0            # a log fault is not a frame error
            (run,) = sp.run_dirs()
            assert 0 < len(whole_rows(run)) < 400        # full, and still whole rows only
            filler.unlink()                              # room again
            stream(sim, fixture_frames, 100, start=400)
            rows = wait_for(lambda: len(whole_rows(run)) == 500 and whole_rows(run), what="500 rows")
            assert [int(r["frame"]) for r in rows] == list(range(1, 501))   # the refused rows came later, in order
        summary_path = run / "summary.json"
        wait_for(summary_path.exists, what="summary.json")
        summary = json.loads(summary_path.read_text())
        assert summary["frames"] == 500 and summary["rows_written"] == 500 and summary["rows_lost"] == 0
        assert summary["log_faults"] > 0 and "No space left" in summary["last_log_fault"]
        assert not (run / ".summary-reserve").exists()
    finally:
        sp.stop()
    assert "Traceback" not in sp.stderr_text(), sp.stderr_text()[-2000:]


def test_a_disk_full_to_the_end_still_gets_its_summary(small_disk, checkpoint_path, fixture_frames):
    sp = start_server(checkpoint_path, small_disk)
    try:
        fill(small_disk, 40_000)
        with SimulatorClient(sp.host, sp.port, timeout_s=20) as sim:
            stream(sim, fixture_frames, 300)
        (run,) = sp.run_dirs()
        wait_for((run / "summary.json").exists, what="summary.json")   # written into the reserved room
        summary = json.loads((run / "summary.json").read_text())
        rows = whole_rows(run)
        assert summary["frames"] == 300 and summary["rows_written"] == len(rows) < 300
        assert summary["rows_lost"] == 300 - len(rows) and summary["log_faults"] > 0
    finally:
        sp.stop()


def test_record_frames_on_a_full_disk_no_torn_jpeg_no_empty_run_folder(small_disk, checkpoint_path, fixture_frames):
    sp = start_server(checkpoint_path, small_disk, "--record-frames")
    try:
        fill(small_disk, 300_000)                  # room for a few dozen frames (9-16 KB each) and the rows
        with SimulatorClient(sp.host, sp.port, timeout_s=20) as sim:
            stream(sim, fixture_frames, 60)
            with SimulatorClient(sp.host, sp.port, timeout_s=20) as second:   # a new connection, disk full
                stream(second, fixture_frames, 5)
        wait_for(lambda: all((d / "summary.json").exists() for d in sp.run_dirs()), what="summaries")
        runs = sp.run_dirs()
        assert runs
        for run in runs:           # every run folder is a real log: whole rows, a summary, no leftovers
            rows = whole_rows(run)
            assert rows, run
            assert not list(run.rglob("*.tmp")), list(run.rglob("*.tmp"))
        first = runs[0]
        rows = whole_rows(first)
        named = {r["frame_file"] for r in rows if r["frame_file"]}
        on_disk = {f"frames/{p.name}" for p in (first / "frames").iterdir()}
        assert named == on_disk                    # no JPEG without a row, no row naming a missing JPEG
        assert 0 < len(named) < 60                 # some saved, then the disk was full
        for r in rows:
            if r["frame_file"]:
                i = int(r["frame"]) - 1
                assert (first / r["frame_file"]).read_bytes() == fixture_frames[i % len(fixture_frames)]
        summary = json.loads((first / "summary.json").read_text())
        assert summary["frames"] == 60 and summary["frames_not_saved"] == 60 - len(named)
    finally:
        sp.stop()
    assert "Traceback" not in sp.stderr_text(), sp.stderr_text()[-2000:]


def test_a_folder_unwritable_for_a_while_loses_no_row(tmp_path, checkpoint_path, fixture_frames):
    """frames/ read-only from frame 61 to 100 (a bind mount: root ignores permission bits):
    rows 61-100 are there without a frame file, saving resumes at 101, summary.json comes."""
    log_dir = tmp_path / "runs"
    sp = start_server(checkpoint_path, log_dir, "--record-frames")
    frames_dir = None
    try:
        with SimulatorClient(sp.host, sp.port, timeout_s=20) as sim:
            stream(sim, fixture_frames, 60)
            (run,) = sp.run_dirs()
            frames_dir = run / "frames"
            _mount("--bind", str(frames_dir), str(frames_dir))
            _mount("-o", "remount,bind,ro", str(frames_dir))
            stream(sim, fixture_frames, 40, start=60)
            assert "Read-only file system" in status(sp)["last_log_fault"]
            _umount(frames_dir)
            frames_dir = None
            stream(sim, fixture_frames, 20, start=100)
        wait_for((run / "summary.json").exists, what="summary.json")
        rows = whole_rows(run)
        assert [int(r["frame"]) for r in rows] == list(range(1, 121))
        assert all(r["frame_file"] for r in rows[:60]) and all(r["frame_file"] for r in rows[100:])
        assert not any(r["frame_file"] for r in rows[60:100])
        summary = json.loads((run / "summary.json").read_text())
        assert summary["frames"] == 120 and summary["frames_not_saved"] == 40 and summary["rows_lost"] == 0
    finally:
        if frames_dir is not None:
            _umount(frames_dir)
        sp.stop()


def test_an_existing_unwritable_log_dir_is_refused_at_start(tmp_path, checkpoint_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    _mount("-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro))
    try:
        res = run_cli("-m", "drive_server", "--model", str(checkpoint_path), "--port", "0", "--log-dir", str(ro),
                      timeout_s=60)
    finally:
        _umount(ro)
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "cannot write in --log-dir" in lines[0], res.stderr[-2000:]


def test_sighup_closes_the_run_logs_like_sigterm(tmp_path, checkpoint_path, fixture_frames):
    sp = start_server(checkpoint_path, tmp_path / "runs")
    with contextlib.ExitStack() as stack:
        sim = stack.enter_context(SimulatorClient(sp.host, sp.port, timeout_s=20))
        stream(sim, fixture_frames, 50)
        assert sp.stop(signal.SIGHUP) == 0
    (run,) = sp.run_dirs()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["frames"] == len(read_rows(run)) == 50
    assert "SIGHUP" in summary["end_reason"]
