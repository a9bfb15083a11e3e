"""Shared test fixtures: small seeded checkpoints, real fixture frames, real server processes."""
from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

# Training run by the tests (and their subprocesses) keeps its frame cache in a folder of its own,
# never in the user's ~/.cache (models.training.cache.default_cache_dir reads this variable).
_TEST_CACHE = tempfile.mkdtemp(prefix="laksnet-test-frame-cache-")
os.environ["LAKSNET_CACHE_DIR"] = _TEST_CACHE
atexit.register(shutil.rmtree, _TEST_CACHE, True)

from server_process import ServerProcess, server_env, start_drive_server

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"
SERVER_START_TIMEOUT_S = 90.0


def make_checkpoint(path: Path, arch: str = "laksnet", seed: int = 0) -> Path:
    """A small untrained checkpoint with fixed weights (seeded), saved the project's way."""
    import torch

    from models.core.checkpoint import save_checkpoint
    from models.core.registry import create_model, get_preprocess

    torch.manual_seed(seed)
    model = create_model(arch)
    return save_checkpoint(path, model, arch, {}, get_preprocess(arch), {"seed": seed, "purpose": "tests"})


@pytest.fixture(scope="session")
def checkpoint_path(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "laksnet-seed0.pt")


@pytest.fixture(scope="session")
def fixture_frames() -> list[bytes]:
    """Center-camera JPEGs (320x160) of the lake fixture recording, in recording order."""
    from models.recordings.drivelog import read_recording

    rec = read_recording(FIXTURES / "lake_a_40")
    frames = [row.center.read_bytes() for row in rec.rows]
    assert len(frames) >= 20
    return frames


@pytest.fixture(scope="session")
def offline_predictions(checkpoint_path, fixture_frames) -> list[float]:
    """What the model predicts for each fixture frame offline: plain torch, models.core.preprocess."""
    import torch

    from models.core.checkpoint import load_checkpoint
    from models.core.preprocess import jpeg_to_input

    ckpt = load_checkpoint(checkpoint_path)
    with torch.no_grad():
        raw = [float(ckpt.model(jpeg_to_input(j, ckpt.preprocess))[0, 0]) for j in fixture_frames]
    return [max(-1.0, min(1.0, r)) for r in raw]


def start_server(model: Path, log_dir: Path, *extra: str, log_level: str = "WARNING") -> ServerProcess:
    """`python -m drive_server --model MODEL --port 0 --log-dir LOG_DIR ...` as a real process."""
    return start_drive_server(model, log_dir, *extra, log_level=log_level, timeout_s=SERVER_START_TIMEOUT_S)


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
