"""A second drive server on a port that a drive server already listens on is refused.

eventlet.listen turns SO_REUSEPORT on for a fixed port; two drive servers with it both listen and
the kernel splits the simulator's connections between them (a stale server answers part of a
run). These tests start real `python -m drive_server` processes on one fixed port.
"""
from __future__ import annotations

import socket
import subprocess
import sys
import time

from server_process import REPO, server_env, start_process

from conftest import SERVER_START_TIMEOUT_S


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve_on(port: int, checkpoint_path, log_dir):
    cmd = [sys.executable, "-m", "drive_server", "--model", str(checkpoint_path), "--port", str(port),
           "--log-dir", str(log_dir), "--log-level", "WARNING", "--runtime", "torch"]
    return start_process(cmd, log_dir=log_dir, timeout_s=SERVER_START_TIMEOUT_S)


def _start_or_refuse(cmd: list[str], out_dir) -> tuple[int | None, str, str]:
    """Run cmd until it exits or says it is listening: (exit status or None if it listens, stdout, stderr)."""
    out, err = out_dir / "stdout.txt", out_dir / "stderr.txt"
    with open(out, "w") as fo, open(err, "w") as fe:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=fo, stderr=fe, env=server_env())
    try:
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while time.monotonic() < deadline and proc.poll() is None and "listening" not in out.read_text():
            time.sleep(0.1)
        rc = proc.poll()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
    return rc, out.read_text(), err.read_text()


def test_second_drive_server_on_the_same_port_is_refused(tmp_path, checkpoint_path):
    port = _free_port()
    first = _serve_on(port, checkpoint_path, tmp_path / "runs1")
    try:
        assert first.port == port
        rc, out, err = _start_or_refuse(
            [sys.executable, "-m", "drive_server", "--model", str(checkpoint_path), "--port", str(port),
             "--log-dir", str(tmp_path / "runs2"), "--runtime", "torch", "--log-level", "WARNING"], tmp_path)
        assert first.alive(), first.stderr_text()
    finally:
        first.stop()
    assert "listening" not in out, f"a second drive server started on port {port}: {out}"
    assert rc == 2, (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "is in use" in lines[0] and str(port) in lines[0], err
    assert "Traceback" not in err


def test_port_is_free_again_after_a_stop(tmp_path, checkpoint_path):
    """SO_REUSEADDR stays on: a server restarted on the same port right after a stop binds."""
    port = _free_port()
    first = _serve_on(port, checkpoint_path, tmp_path / "runs1")
    assert first.stop() == 0, first.stderr_text()
    second = _serve_on(port, checkpoint_path, tmp_path / "runs2")
    try:
        assert second.port == port
    finally:
        second.stop()
