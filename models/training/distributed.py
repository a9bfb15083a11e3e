"""DistributedDataParallel plumbing for `torchrun --nproc_per_node=N python -m models.train ...` and for
`python -m models.train --procs N` (launch_local: N local CPU processes started by the run itself).

Without torchrun's environment (WORLD_SIZE unset or 1) everything is a no-op single process.
Backend: NCCL when training on CUDA, gloo on the CPU. Rank 0 writes checkpoints, plots and the run's
state (with every rank's torch RNG state, gathered by all_gather_objects).

launch_local starts the N processes with multiprocessing's "spawn" (a fresh interpreter each: no
forked OpenMP state), each in its own process group, so that a terminal's Ctrl-C reaches the
launcher only and each process gets each signal once: the launcher forwards SIGTERM/SIGINT to all
of them (the training then writes its state and stops, as one process would). A process that fails
makes the launcher stop the others (SIGTERM, then SIGKILL after a grace period); a launcher that
dies (even by SIGKILL) is noticed by its processes (DistContext.launcher_gone), which then write
their state and stop.
"""
from __future__ import annotations

import contextlib
import datetime
import logging
import multiprocessing
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass

import torch
import torch.distributed as dist

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None
    launcher_pid: int | None = None      # launch_local's process (None: torchrun or a single process)

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def launcher_gone(self) -> bool:
        """True when launch_local started this process and has died since (its parent changed)."""
        return self.launcher_pid is not None and os.getppid() != self.launcher_pid


def init_distributed(device_type: str, timeout_s: float) -> DistContext:
    """Join the process group torchrun or launch_local set up (nothing without one). `timeout_s`: how long a
    collective waits for the other processes (models.train's --dist-timeout-min)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistContext()
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    backend = "nccl" if device_type == "cuda" else "gloo"
    if device_type == "cuda":
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    log.info("DDP rank %d/%d (local %d) backend %s", rank, world_size, local_rank, backend)
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    return DistContext(rank=rank, world_size=world_size, local_rank=local_rank, backend=backend,
                       launcher_pid=int(launcher) if launcher else None)


def all_reduce_sum(values: list[float], ctx: DistContext, device: torch.device) -> list[float]:
    """Sum floats over all processes (identity without DDP)."""
    if not ctx.enabled:
        return list(values)
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t.tolist()


def all_gather_objects(value, ctx: DistContext) -> list:
    """Every process's picklable `value`, in rank order ([value] without DDP)."""
    if not ctx.enabled:
        return [value]
    out = [None] * ctx.world_size
    dist.all_gather_object(out, value)
    return out


def barrier(ctx: DistContext) -> None:
    if ctx.enabled:
        dist.barrier()


def cleanup(ctx: DistContext) -> None:
    if ctx.enabled and dist.is_initialized():
        dist.destroy_process_group()


# ---------------------------------------------------------------- local processes (--procs N)
LAUNCHER_PID_ENV = "MODELS_TRAIN_LAUNCHER_PID"
STOP_GRACE_S = 30.0          # after a failed process: how long the others get to stop before SIGKILL
POLL_S = 0.2


class LaunchError(RuntimeError):
    """A launched process failed; the message is its error (or its exit code)."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _child(fn, arg, rank: int, world_size: int, port: int, launcher_pid: int, results, log_level: int,
           log_format: str | None) -> None:
    os.setpgid(0, 0)                       # the terminal's Ctrl-C goes to the launcher, which forwards it once
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world_size),
                       "LOCAL_WORLD_SIZE": str(world_size), LAUNCHER_PID_ENV: str(launcher_pid)})
    if log_format is not None:
        logging.basicConfig(level=log_level, format=log_format)
    try:
        out = fn(arg)
    except (ValueError, KeyError) as exc:  # the errors main() reports in one line
        _report(results, (rank, "error", str(exc)))
        raise SystemExit(2) from None
    _report(results, (rank, "ok", out))
    # The run is over (state and checkpoint written, process group destroyed, result reported).
    # Leave without the interpreter's finalization: there, gloo's C++ threads can still be torn
    # down and abort the process ("terminate called without an active exception", exit -6; seen
    # once on a SIGTERM-stopped rank), which the launcher would report as a failed run.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _report(results, item) -> None:
    try:
        results.put(item)
    except OSError:                        # the launcher is gone (its state was written all the same)
        log.warning("rank %d: the --procs launcher is gone; nobody to report to", item[0])


def launch_local(fn, arg, nprocs: int, timeout_s: float | None = None):
    """Run fn(arg) in `nprocs` spawned processes forming one gloo process group (ranks 0..N-1, the
    environment torchrun would give them); return rank 0's return value. fn and arg must be
    picklable (a module-level function). A process raising ValueError/KeyError re-raises here as
    ValueError with its message; any other failure raises LaunchError. SIGTERM/SIGINT received
    here are forwarded to every process, which decide what to do (models.train writes its state)."""
    ctx = multiprocessing.get_context("spawn")
    results = ctx.SimpleQueue()
    root = logging.getLogger()
    fmt = root.handlers[0].formatter._fmt if root.handlers and root.handlers[0].formatter else None
    port = _free_port()
    procs = [ctx.Process(target=_child, args=(fn, arg, r, nprocs, port, os.getpid(), results, root.level, fmt),
                         name=f"train-rank{r}") for r in range(nprocs)]
    previous: dict[int, object] = {}

    def forward(signum, _frame):
        for p in procs:
            if p.pid is not None and p.exitcode is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signum)

    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            previous[sig] = signal.signal(sig, forward)
        except ValueError:                 # not the main thread: no forwarding
            pass
    try:
        for p in procs:
            p.start()
        outcome: dict[int, tuple[str, object]] = {}
        t0, failed_at = time.monotonic(), None
        while any(p.exitcode is None for p in procs):
            for p in procs:
                p.join(POLL_S / len(procs))
            while not results.empty():
                rank, kind, value = results.get()
                outcome[rank] = (kind, value)
            bad = [p for p in procs if p.exitcode not in (None, 0)]
            if bad and failed_at is None:
                failed_at = time.monotonic()
                for p in procs:
                    if p.exitcode is None:
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(p.pid, signal.SIGTERM)
            late = failed_at is not None and time.monotonic() - failed_at > STOP_GRACE_S
            if late or (timeout_s is not None and time.monotonic() - t0 > timeout_s):
                for p in procs:
                    if p.exitcode is None:
                        p.kill()
        while not results.empty():
            rank, kind, value = results.get()
            outcome[rank] = (kind, value)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for p in procs:
            if p.exitcode is None and p.pid is not None:
                p.kill()
            p.join(5.0)
    errors = [v for k, v in outcome.values() if k == "error"]
    if errors:
        raise ValueError(errors[0])
    codes = {p.name: p.exitcode for p in procs}
    if any(c != 0 for c in codes.values()) or outcome.get(0, ("", None))[0] != "ok":
        raise LaunchError(f"training processes failed (exit codes {codes}); see their messages above")
    return outcome[0][1]

