"""Read a run folder (telemetry.csv + summary.json) tolerantly: the one reader of telemetry.csv
(reports, replay of a run folder and the tests all read it through read_table / read_rows /
load_run).

Tolerates what real run folders look like: runs from older versions (columns missing: they are
listed in RunData.notes and their plots say so), runs cut short by Ctrl-C or a kill (no
summary.json, a last line without its newline), runs with no frames at all, and cells that are not
numbers (read as NaN). A path that is not a run folder raises RunError with one clear line.
"""
from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drive_server.faults import kind_of_legacy_error
from drive_server.stats import STAGES, percentiles

#: telemetry.csv columns as the current server writes them (drive_server.runlog.CSV_COLUMNS).
#: Kept here too so that a report can say what an older run folder lacks, even if runlog changes.
KNOWN_COLUMNS = (
    "frame", "time_s", "event", "speed_mph", "telemetry_steering_deg", "telemetry_throttle",
    "predicted_steering", "sent_steering", "sent_throttle", "p_term", "i_term",
    "latency_ms", "decode_ms", "preprocess_ms", "inference_ms", "frame_file", "error", "fault",
)
TEXT_COLUMNS = ("event", "frame_file", "error", "fault")
#: Columns an older run folder may lack without losing anything: `fault` (the kind of each error,
#: drive_server.faults) is then read from its error text's prefix (RunData.fault_kind).
DERIVED_COLUMNS = ("fault",)
NUMERIC_COLUMNS = tuple(c for c in KNOWN_COLUMNS if c not in TEXT_COLUMNS)


class RunError(Exception):
    """A path that cannot be reported on (one line for the user)."""


@dataclass
class RunData:
    dir: Path
    summary: dict                      # summary.json, or {} when absent/unreadable
    has_summary: bool
    header: list[str]
    num: dict[str, np.ndarray]         # numeric columns (NaN where empty/unparseable/missing)
    text: dict[str, list[str]]         # event, frame_file, error ('' where missing)
    missing_columns: list[str]
    extra_columns: list[str]
    truncated_last_line: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.dir.name

    @property
    def n(self) -> int:
        return len(self.text["event"])

    def has(self, column: str) -> bool:
        return column not in self.missing_columns

    def t(self) -> np.ndarray:
        """Seconds since the first frame (frame index when time_s is missing)."""
        ts = self.num["time_s"]
        if self.has("time_s") and self.n and np.isfinite(ts).any():
            first = ts[np.isfinite(ts)][0]
            return ts - first
        return np.arange(self.n, dtype=np.float64)

    @property
    def time_label(self) -> str:
        return "time (s)" if self.has("time_s") else "frame"

    def label(self) -> str:
        """Short label for legends: checkpoint file name + folder name."""
        model = self.summary.get("model")
        return f"{Path(str(model)).name} ({self.name})" if model else self.name

    def error_rows(self) -> list[int]:
        return [i for i, e in enumerate(self.text["error"]) if e]

    def fault_kind(self, row: int) -> str:
        """The fault kind of an error row: its `fault` cell (drive_server.faults), or for a run
        folder written before that column existed, the prefix of its error text."""
        return self.text["fault"][row] or kind_of_legacy_error(self.text["error"][row])

    def error_kinds(self) -> dict[str, int]:
        kinds: dict[str, int] = {}
        for j in self.error_rows():
            kind = self.fault_kind(j)
            kinds[kind] = kinds.get(kind, 0) + 1
        return kinds

    def is_builtin(self) -> bool:
        """A run driven by the built-in simulator (its metrics were merged into summary.json)."""
        return "track" in self.summary and ("clock" in self.summary or "mean_abs_cte_m" in self.summary)

    def stats(self) -> dict:
        """Numbers computed from telemetry.csv alone (what the plots show)."""
        lat = self.num["latency_ms"]
        lat = lat[np.isfinite(lat)]
        t = self.t()
        ft = t[np.isfinite(t)]
        out = {
            "frames": self.n,
            "errors": len(self.error_rows()),
            "error_kinds": self.error_kinds(),
            "duration_s": float(ft[-1] - ft[0]) if ft.size >= 2 and self.has("time_s") else None,
            "latency_ms": percentiles(lat, decimals=None),     # the page rounds them once
            "stage_ms_p50": {s: _median(self.num[f"{s}_ms"]) for s in STAGES},
            "recorded_frames": sum(1 for f in self.text["frame_file"] if f),
        }
        return out


def _median(values: np.ndarray) -> float | None:
    v = values[np.isfinite(values)]
    return float(np.median(v)) if v.size else None


def _to_float(cell: str) -> float:
    try:
        value = float(cell)
    except (TypeError, ValueError):
        return math.nan
    return value if math.isfinite(value) else math.nan


@dataclass
class Table:
    """telemetry.csv as read: the header, the rows of the header's width, and what was odd."""
    header: list[str]
    body: list[list[str]]
    truncated_last_line: bool
    notes: list[str]

    def dicts(self) -> list[dict]:
        return [dict(zip(self.header, r)) for r in self.body]


def read_table(csv_path: str | Path) -> Table:
    """Read a telemetry.csv tolerantly: a last line cut off mid-write (a run interrupted, or the
    server still writing) and rows of the wrong width are left out and noted, undecodable bytes
    are replaced. Raises OSError when the file cannot be read."""
    text = Path(csv_path).read_bytes().decode("utf-8", errors="replace")
    notes: list[str] = []
    truncated = False
    if text and not text.endswith("\n"):
        # the run log writes whole lines; a missing newline means the run was cut while writing
        cut = text.rfind("\n")
        if cut >= 0:
            truncated = True
            text = text[:cut + 1]
            notes.append("the last line of telemetry.csv was cut off (run interrupted): it is ignored")
    rows = list(csv.reader(io.StringIO(text)))
    header = [h.strip() for h in rows[0]] if rows else []
    body = rows[1:]
    if not header:
        notes.append("telemetry.csv is empty (not even a header): the run has no frames")
    width = len(header)
    bad = [i for i, r in enumerate(body) if len(r) != width]
    if bad:
        notes.append(f"{len(bad)} row(s) of telemetry.csv have the wrong number of fields: ignored "
                     f"(first at data row {bad[0] + 1})")
        body = [r for r in body if len(r) == width]
    return Table(header=header, body=body, truncated_last_line=truncated, notes=notes)


def read_rows(run_dir: str | Path) -> list[dict]:
    """The readable rows of run_dir/telemetry.csv as dicts of strings (replay of a run folder,
    tests). Raises OSError when there is no readable telemetry.csv."""
    return read_table(Path(run_dir) / "telemetry.csv").dicts()


def load_run(path: str | Path) -> RunData:
    """Read one run folder; RunError (one line) when it is not one."""
    run_dir = Path(path)
    if not run_dir.exists():
        raise RunError(f"{path}: no such run folder")
    if not run_dir.is_dir():
        raise RunError(f"{path}: not a folder (give a run folder such as runs/20261212-203144-1)")
    csv_path = run_dir / "telemetry.csv"
    if not csv_path.is_file():
        raise RunError(f"{path}: no telemetry.csv here: not a run folder of the drive server")
    try:
        table = read_table(csv_path)
    except OSError as exc:
        raise RunError(f"{csv_path}: cannot read: {exc.strerror or exc}") from None
    header, body, truncated, notes = table.header, table.body, table.truncated_last_line, list(table.notes)
    index = {name: i for i, name in enumerate(header)}
    missing = ([c for c in KNOWN_COLUMNS if c not in index and c not in DERIVED_COLUMNS] if header
               else list(KNOWN_COLUMNS))
    extra = [c for c in header if c not in KNOWN_COLUMNS]
    if header and missing:
        notes.append("telemetry.csv has no column " + ", ".join(missing)
                     + " (an older version of the server?): those plots are left out")
    n = len(body)
    num = {}
    for col in NUMERIC_COLUMNS:
        if col in index:
            j = index[col]
            num[col] = np.array([_to_float(r[j]) for r in body], dtype=np.float64)
        else:
            num[col] = np.full(n, np.nan)
    txt = {}
    for col in TEXT_COLUMNS:
        if col in index:
            j = index[col]
            txt[col] = [r[j] for r in body]
        else:
            txt[col] = ["" for _ in range(n)]
    if "frame" not in index:
        num["frame"] = np.arange(1, n + 1, dtype=np.float64)

    summary: dict = {}
    has_summary = False
    sp = run_dir / "summary.json"
    if sp.is_file():
        try:
            loaded = json.loads(sp.read_text(encoding="utf-8"))
            if isinstance(loaded, dict):
                summary, has_summary = loaded, True
            else:
                notes.append("summary.json is not a JSON object: ignored")
        except (OSError, ValueError) as exc:
            notes.append(f"summary.json cannot be read ({type(exc).__name__}): numbers come from "
                         "telemetry.csv only")
    else:
        notes.append("no summary.json (the run was cut short, e.g. by Ctrl-C, or is still going): "
                     "numbers come from telemetry.csv only")
    if has_summary and isinstance(summary.get("frames"), int) and summary["frames"] != n:
        notes.append(f"summary.json counts {summary['frames']} frames, telemetry.csv has {n} "
                     "readable rows")
    if n == 0 and header:
        notes.append("the run has no frames (no telemetry was answered)")
    return RunData(dir=run_dir, summary=summary, has_summary=has_summary, header=header, num=num,
                   text=txt, missing_columns=missing, extra_columns=extra,
                   truncated_last_line=truncated, notes=notes)
