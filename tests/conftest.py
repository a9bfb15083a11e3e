"""Shared test fixtures: small seeded checkpoints, real fixture frames, real server processes."""
from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"
LISTENING_RE = re.compile(r"listening on http://\[?([0-9a-fA-F.:]+)\]?:(\d+)")
SERVER_START_TIMEOUT_S = 90.0


def make_checkpoint(path: Path, arch: str = "laksnet", seed: int = 0) -> Path:
    """A small untrained checkpoint with fixed weights (seeded), saved the project's way."""
    import torch

    from models.checkpoint import save_checkpoint
    from models.registry import create_model, get_preprocess

    torch.manual_seed(seed)
    model = create_model(arch)
    return save_checkpoint(path, model, arch, {}, get_preprocess(arch), {"seed": seed, "purpose": "tests"})


@pytest.fixture(scope="session")
def checkpoint_path(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "laksnet-seed0.pt")


@pytest.fixture(scope="session")
def fixture_frames() -> list[bytes]:
    """Center-camera JPEGs (320x160) of the lake fixture recording, in recording order."""
    from models.recordings import read_recording

    rec = read_recording(FIXTURES / "lake_a_40")
    frames = [row.center.read_bytes() for row in rec.rows]
    assert len(frames) >= 20
    return frames


@pytest.fixture(scope="session")
def offline_predictions(checkpoint_path, fixture_frames) -> list[float]:
    """What the model predicts for each fixture frame offline: plain torch, models.preprocess."""
    import torch

    from models.checkpoint import load_checkpoint
    from models.preprocess import jpeg_to_input

    ckpt = load_checkpoint(checkpoint_path)
    with torch.no_grad():
        raw = [float(ckpt.model(jpeg_to_input(j, ckpt.preprocess))[0, 0]) for j in fixture_frames]
    return [max(-1.0, min(1.0, r)) for r in raw]


@dataclass
class ServerProc:
    proc: subprocess.Popen
    host: str
    port: int
    log_dir: Path
    stdout_lines: list[str] = field(default_factory=list)
    stderr_lines: list[str] = field(default_factory=list)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
        return self.proc.returncode

    def run_dirs(self) -> list[Path]:
        return sorted(p for p in self.log_dir.iterdir() if p.is_dir()) if self.log_dir.exists() else []

    def stderr_text(self) -> str:
        return "".join(self.stderr_lines)


def _pump(stream, sink: list[str], q: queue.Queue | None) -> None:
    for line in iter(stream.readline, ""):
        sink.append(line)
        if q is not None:
            q.put(line)
    stream.close()


def server_env() -> dict:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def start_server(model: Path, log_dir: Path, *extra: str, log_level: str = "WARNING") -> ServerProc:
    """`python -m drive_server --model MODEL --port 0 --log-dir LOG_DIR ...` as a real process."""
    cmd = [sys.executable, "-m", "drive_server", "--model", str(model), "--port", "0",
           "--log-dir", str(log_dir), "--log-level", log_level, *extra]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=server_env())
    out_q: queue.Queue = queue.Queue()
    sp = ServerProc(proc=proc, host="", port=0, log_dir=log_dir)
    threading.Thread(target=_pump, args=(proc.stdout, sp.stdout_lines, out_q), daemon=True).start()
    threading.Thread(target=_pump, args=(proc.stderr, sp.stderr_lines, None), daemon=True).start()
    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or proc.poll() is not None:
            proc.kill()
            proc.wait(timeout=10)
            time.sleep(0.2)
            raise RuntimeError(f"server did not start (rc {proc.returncode}):\n{sp.stderr_text()[-3000:]}")
        try:
            line = out_q.get(timeout=min(remaining, 0.5))
        except queue.Empty:
            continue
        m = LISTENING_RE.search(line)
        if m:
            sp.host, sp.port = m.group(1), int(m.group(2))
            return sp


def wait_for(predicate, timeout_s: float = 10.0, interval_s: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture(scope="module")
def server(checkpoint_path, tmp_path_factory):
    """One real drive server process per test module, on an ephemeral loopback port."""
    sp = start_server(checkpoint_path, tmp_path_factory.mktemp("runs"))
    yield sp
    sp.stop()


def run_cli(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s, env=server_env())
