"""Command line: python -m drive_server --model checkpoints/laksnet.pt

Start-up errors (missing or unsafe checkpoint, port in use, an unwritable --log-dir, bad option)
are one line on stderr and exit status 2. SIGINT, SIGTERM and SIGHUP stop it cleanly (every run
log closed, its summary.json written). Once listening, one line on stdout gives the real address
("drive server listening on http://127.0.0.1:4567"), useful with --port 0.
"""
from __future__ import annotations

import argparse
import errno
import json
import logging
import os
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path

from models.core.vehicle import MAX_SPEED_MPH

log = logging.getLogger("drive_server")

EXIT_STARTUP_ERROR = 2


class StartupError(Exception):
    """An error before the server runs: reported as one line."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m drive_server",
                                description="Drive the Udacity simulator (autonomous mode) with a trained model.")
    p.add_argument("--model", required=True, help="checkpoint file (e.g. checkpoints/laksnet.pt)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=4567, help="port (default 4567, the simulator's; 0 = any free port)")
    p.add_argument("--speed", type=float, default=10.0, metavar="MPH", help="target speed in mph (default 10)")
    p.add_argument("--log-dir", default="runs", help="where run folders go (default runs/)")
    p.add_argument("--record-frames", action="store_true", help="also keep every received JPEG in the run folder")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:N")
    p.add_argument("--runtime", default="auto", choices=("auto", "torch", "onnx"),
                   help="inference runtime (auto: ONNX Runtime on CPU, torch on CUDA)")
    p.add_argument("--threads", type=int, default=None, help="inference threads (default 1 on <= 2 cores, else 2)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.add_argument("--max-message-kib", type=int, default=1024,
                   help="largest WebSocket message accepted, KiB (default 1024; a frame is ~30)")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="a browser origin allowed besides this machine (repeatable)")
    p.add_argument("--control-dt-s", type=float, default=None, metavar="S",
                   help="fixed time step for the speed controller, for a lockstep simulator "
                        "(default: the measured time between frames)")
    p.add_argument("--no-fast-unmask", action="store_true", help=argparse.SUPPRESS)  # benchmarks only
    sim = p.add_argument_group("built-in simulator")
    sim.add_argument("--simulator", choices=("builtin",), default=None,
                     help="drive the built-in headless simulator instead of waiting for Unity")
    sim.add_argument("--duration", type=float, default=150.0, metavar="S", help="simulated seconds (default 150)")
    sim.add_argument("--track", default=None, help="built-in track name")
    sim.add_argument("--seed", type=int, default=None, help="built-in simulator seed")
    sim.add_argument("--realtime", action="store_true",
                     help="run the built-in simulator in real time (default: lockstep, fixed dt)")
    sim.add_argument("--sim-out", default=None, help="folder for the simulator's top-down PNG (default: the run folder)")
    from drive_server.sim.conditions import Conditions
    Conditions.add_arguments(sim)
    return p


def _setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level), format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    # The Socket.IO/Engine.IO/eventlet libraries are chatty at INFO (one line per packet).
    for name in ("socketio", "engineio", "drive_server.wsgi", "onnx_ir", "onnxscript", "torch.onnx"):
        logging.getLogger(name).setLevel(max(logging.WARNING, getattr(logging, level)))


def check_writable(log_dir: Path) -> None:
    """Raise StartupError unless a file can really be written in log_dir (a read-only or full
    file system, a folder without write permission): os.access says yes to root everywhere."""
    probe = log_dir / f".write-test-{os.getpid()}"
    try:
        with open(probe, "wb") as f:
            f.write(b"\0" * 4096)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise StartupError(f"cannot write in --log-dir {log_dir}: {exc.strerror or exc}") from None
    finally:
        try:
            probe.unlink(missing_ok=True)
        except OSError:
            pass


def _build(args):
    # Imported here so that --help and argument errors stay fast.
    from drive_server.server import DriveServer
    from models.core.checkpoint import CheckpointError
    from models.core.pilot import Pilot, PilotError

    if args.speed <= 0 or args.speed > MAX_SPEED_MPH:
        raise StartupError(f"--speed {args.speed}: must be in (0, {MAX_SPEED_MPH:g}] mph "
                           f"(the car's top speed is {MAX_SPEED_MPH:g})")
    if not 0 <= args.port <= 65535:
        raise StartupError(f"--port {args.port}: must be 0..65535")
    log_dir = Path(args.log_dir)
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StartupError(f"cannot create --log-dir {log_dir}: {exc.strerror or exc}") from None
    check_writable(log_dir)
    if args.control_dt_s is not None and not (0 < args.control_dt_s <= 1):
        raise StartupError(f"--control-dt-s must be in (0, 1] seconds, got {args.control_dt_s}")
    fixed_dt_s = args.control_dt_s
    session_fn = None
    if args.simulator == "builtin":
        from drive_server.sim import LOCKSTEP_DT_S
        from drive_server.sim.session import drive_session
        session_fn = drive_session
        if fixed_dt_s is None and not args.realtime:
            fixed_dt_s = LOCKSTEP_DT_S
    try:
        pilot = Pilot(args.model, device=args.device, runtime=args.runtime, threads=args.threads)
    except (CheckpointError, PilotError) as exc:
        raise StartupError(str(exc)) from None
    server = DriveServer(pilot, target_speed_mph=args.speed, log_dir=log_dir, record_frames=args.record_frames,
                         fixed_dt_s=fixed_dt_s, max_message_bytes=args.max_message_kib * 1024,
                         fast_unmask=not args.no_fast_unmask, allowed_origins=tuple(args.allow_origin))
    host = "127.0.0.1" if args.simulator == "builtin" else args.host
    port = 0 if args.simulator == "builtin" else args.port
    try:
        sock = server.listen(host, port)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise StartupError(f"port {port} on {host} is in use (another drive server or program?); "
                               "stop it or choose --port") from None
        raise StartupError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    return server, sock, session_fn


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.log_level)
    try:
        server, sock, session_fn = _build(args)
    except StartupError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_STARTUP_ERROR

    def on_signal(signum, _frame):
        server.request_stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    if hasattr(signal, "SIGHUP"):                # a closed terminal or a lost ssh session: a clean stop too
        signal.signal(signal.SIGHUP, on_signal)
    url_host = f"[{server.bound_host}]" if ":" in server.bound_host else server.bound_host
    print(f"drive server listening on http://{url_host}:{server.bound_port} "
          f"(model {server.pilot.arch} from {args.model}, runtime {server.pilot.runtime} on {server.pilot.device}, "
          f"target {args.speed:g} mph, logs in {args.log_dir})", flush=True)
    from drive_server.httpguard import is_loopback

    if not is_loopback(server.bound_host):
        origins = ", ".join(args.allow_origin) or "none"
        log.warning("listening on %s:%s beyond this machine: any program that can reach this address can "
                    "drive the car (the WebSocket) and read the status page, dashboard and camera frames; "
                    "there is no authentication. Browser pages are let in only from this machine and "
                    "--allow-origin (%s)", server.bound_host, server.bound_port, origins)

    if session_fn is None:
        reason = server.serve(sock)
        log.info("stopped: %s", reason)
        return 0
    return _run_builtin(args, server, sock, session_fn)


def _run_builtin(args, server, sock, session_fn) -> int:
    from drive_server.runlog import merge_simulator_metrics
    from drive_server.sim.conditions import Conditions
    from drive_server.sim.render import use_single_thread

    try:
        conditions = Conditions.from_args(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_STARTUP_ERROR
    use_single_thread()      # OpenCV in this process: faster for the simulator's small frames

    result: dict = {}
    # The run folder exists only once the simulator has connected, so without --sim-out the
    # picture is drawn into a scratch folder and moved into the run folder afterwards.
    sim_out = Path(args.sim_out) if args.sim_out else Path(tempfile.mkdtemp(prefix="laksnet-sim-"))

    def target():
        try:
            result["metrics"] = session_fn(server.bound_host, server.bound_port, duration_s=args.duration,
                                           track=args.track, seed=args.seed, realtime=args.realtime,
                                           out_dir=sim_out, conditions=conditions)
        except Exception as exc:  # noqa: BLE001 - reported below, the server must still close its logs
            log.exception("built-in simulator failed")
            result["error"] = f"{type(exc).__name__}: {exc}"

    thread = threading.Thread(target=target, name="builtin-sim", daemon=True)
    thread.start()
    server.serve(sock, until=lambda: not thread.is_alive() and not server.connections)
    thread.join(timeout=5.0)
    if "error" in result:
        print(f"error: built-in simulator failed: {result['error']}", file=sys.stderr)
        return 1
    metrics = result.get("metrics") or {}
    if not server.closed_runs:
        print(json.dumps(metrics, indent=2))
        return 0
    run_dir = server.closed_runs[-1]
    if args.sim_out is None:
        if metrics.get("png") and Path(metrics["png"]).is_file():
            metrics["png"] = str(shutil.move(metrics["png"], run_dir / Path(metrics["png"]).name))
        shutil.rmtree(sim_out, ignore_errors=True)
    summary = merge_simulator_metrics(run_dir, metrics)
    if metrics.get("png"):
        log.info("top-down view of the run: %s", metrics["png"])
    print(_one_line_summary(summary), flush=True)
    print(json.dumps(summary, indent=2))
    return 0


def _one_line_summary(summary: dict) -> str:
    """What a newcomer looks for first: how long the car stayed on the road, and where the log is."""
    latency = summary.get("latency_ms") or {}
    return (f"track {summary.get('track', '?')}: on the road for {summary.get('run_time_s', 0):.1f} s"
            f"{' (then off track)' if summary.get('off_track') else ''}, "
            f"end: {summary.get('end_reason', '?')}, "
            f"{summary.get('distance_m', 0):.0f} m at {summary.get('mean_speed_mph', 0):.1f} mph, "
            f"mean |cte| {summary.get('mean_abs_cte_m', 0):.2f} m, latency p50 {latency.get('p50', 0):.2f} ms; "
            f"run log {summary.get('run_dir', '?')}")
