"""One read-only snapshot of a running drive server's facts: what /status, the run log's metadata
and the dashboard show, built in one place (DriveServer.snapshot) from the server's own state.

The readers never hold the server: the dashboard gets a function that returns a ServerSnapshot,
so it cannot reach into the server's connections or counters (drive_server.dashboard imports
nothing of drive_server.server). Copies only: the counters come from RunStats.snapshot(), each
connection's numbers from its RunStats, so a reader on another thread sees one consistent copy.
Torch-free: the pilot is described by duck typing (checkpoint.path, arch, runtime, device,
threads, spec).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from types import MappingProxyType
from typing import Any, Mapping


@dataclass(frozen=True)
class ModelFacts:
    """The pilot's static facts (they do not change while the server runs)."""
    checkpoint: str
    arch: str
    runtime: str
    device: str
    threads: int | None
    spec: Any                      # the checkpoint's models.core.preprocess.PreprocessSpec

    @classmethod
    def of(cls, pilot) -> "ModelFacts":
        return cls(checkpoint=str(pilot.checkpoint.path), arch=pilot.arch, runtime=pilot.runtime,
                   device=pilot.device, threads=getattr(pilot, "threads", None), spec=pilot.spec)


@dataclass(frozen=True)
class ConnectionFacts:
    """One connected simulator, as the readers see it."""
    sid: str
    client: str                    # remote address:port
    frames: int                    # frames answered (its run log's `frame` column)
    errors: int
    run_time_s: float              # how long its car drove: to the stall when it got stuck
    stuck: bool
    run_dir: str                   # '' while its run log is not open

    @classmethod
    def of(cls, conn) -> "ConnectionFacts":
        """From a drive_server.server.Connection (its RunStats and run log)."""
        st = conn.stats
        return cls(sid=conn.sid, client=conn.remote_addr, frames=st.frames, errors=st.errors,
                   run_time_s=round(st.run_time_s(), 3), stuck=st.stuck.stuck_at_s is not None,
                   run_dir=str(conn.runlog.dir) if conn.runlog is not None else "")

    def as_dict(self) -> dict:
        """Its fields as JSON-ready values (/status's `connections`)."""
        return asdict(self)


@dataclass(frozen=True)
class ServerSnapshot:
    model: ModelFacts
    target_speed_mph: float
    listening: str                 # host:port actually bound
    log_dir: str
    connections: tuple[ConnectionFacts, ...]
    connections_total: int         # connections ever opened
    totals: Mapping[str, Any]      # the server-wide RunStats.snapshot() (read-only)
    recent_latencies_ms: tuple[float, ...]   # the last ones asked for (oldest first), else ()
    log_faults_total: int          # writes the disk refused, all run logs together
    last_log_fault: str

    @classmethod
    def build(cls, *, model: ModelFacts, target_speed_mph: float, listening: str, log_dir: str,
              connections, connections_total: int, totals: dict, recent_latencies_ms=(),
              log_faults_total: int = 0, last_log_fault: str = "") -> "ServerSnapshot":
        return cls(model=model, target_speed_mph=float(target_speed_mph), listening=listening,
                   log_dir=log_dir, connections=tuple(ConnectionFacts.of(c) for c in connections),
                   connections_total=connections_total, totals=MappingProxyType(dict(totals)),
                   recent_latencies_ms=tuple(recent_latencies_ms), log_faults_total=log_faults_total,
                   last_log_fault=last_log_fault)

    def connection(self, sid: str) -> ConnectionFacts | None:
        for c in self.connections:
            if c.sid == sid:
                return c
        return None

    def status(self) -> dict:
        """GET /status and /counters: the totals, the connections, the static facts."""
        out = {"status": "up", "connections_total": self.connections_total,
               "connected_clients": len(self.connections),
               "connections": [c.as_dict() for c in self.connections]}
        out.update(self.totals)
        m = self.model
        out.update(model=m.checkpoint, arch=m.arch, runtime=m.runtime, device=m.device,
                   target_speed_mph=self.target_speed_mph, listening=self.listening, log_dir=self.log_dir,
                   active_runs=[c.run_dir for c in self.connections if c.run_dir],
                   log_faults_total=self.log_faults_total, last_log_fault=self.last_log_fault)
        return out

    def run_meta(self, client: str) -> dict:
        """The server's facts a run log's summary.json starts with, for the connection `client`."""
        m = self.model
        return {"model": m.checkpoint, "arch": m.arch, "runtime": m.runtime, "device": m.device,
                "target_speed_mph": self.target_speed_mph, "client": client}
