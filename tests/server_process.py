"""Start a drive server as a separate process and find its ephemeral port.

`python -m drive_server ... --port 0` prints `drive server listening on http://HOST:PORT ...`
once it accepts connections; this module starts such a process (or any command that prints the
same kind of line, like benchmarks/baseline_drivepy.py), waits for that line with a timeout, and
stops it with SIGTERM (then SIGKILL). Used by the tests, the benchmarks and Table 2.
"""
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

REPO = Path(__file__).resolve().parents[1]
LISTENING_RE = re.compile(r"listening on http://\[?([0-9a-fA-F.:]+)\]?:(\d+)")
START_TIMEOUT_S = 90.0


@dataclass
class ServerProcess:
    proc: subprocess.Popen
    host: str
    port: int
    log_dir: Path | None = None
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
        if self.log_dir is None or not self.log_dir.exists():
            return []
        return sorted(p for p in self.log_dir.iterdir() if p.is_dir())

    def stderr_text(self) -> str:
        return "".join(self.stderr_lines)

    def __enter__(self) -> "ServerProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def server_env() -> dict:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _pump(stream, sink: list[str], q: queue.Queue | None) -> None:
    for line in iter(stream.readline, ""):
        sink.append(line)
        if q is not None:
            q.put(line)
    stream.close()


def start_process(cmd: list[str], *, log_dir: Path | None = None, env: dict | None = None,
                  timeout_s: float = START_TIMEOUT_S, cwd: str | Path = REPO) -> ServerProcess:
    """Run `cmd` (in cwd, this checkout by default) and return once it prints its
    `listening on http://HOST:PORT` line."""
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env if env is not None else server_env())
    out_q: queue.Queue = queue.Queue()
    sp = ServerProcess(proc=proc, host="", port=0, log_dir=log_dir)
    threading.Thread(target=_pump, args=(proc.stdout, sp.stdout_lines, out_q), daemon=True).start()
    threading.Thread(target=_pump, args=(proc.stderr, sp.stderr_lines, None), daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or proc.poll() is not None:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)
            time.sleep(0.2)   # let the pump threads collect the last stderr lines
            raise RuntimeError(f"{' '.join(map(str, cmd[:4]))} ... did not start (rc {proc.returncode}):\n"
                               f"{sp.stderr_text()[-3000:]}")
        try:
            line = out_q.get(timeout=min(remaining, 0.5))
        except queue.Empty:
            continue
        m = LISTENING_RE.search(line)
        if m:
            sp.host, sp.port = m.group(1), int(m.group(2))
            return sp


def start_drive_server(model: str | Path, log_dir: str | Path, *extra: str, log_level: str = "WARNING",
                       env: dict | None = None, timeout_s: float = START_TIMEOUT_S) -> ServerProcess:
    """`python -m drive_server --model MODEL --port 0 --log-dir LOG_DIR ...` as a real process."""
    cmd = [sys.executable, "-m", "drive_server", "--model", str(model), "--port", "0",
           "--log-dir", str(log_dir), "--log-level", log_level, *extra]
    return start_process(cmd, log_dir=Path(log_dir), env=env, timeout_s=timeout_s)
