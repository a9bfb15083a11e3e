"""Read Udacity-simulator recordings (driving_log.csv + IMG/) as real simulators write them.

Public API (the drive server's replay client uses it too):

    rec = read_recording("path/to/recording")   # a folder with driving_log.csv, or the CSV itself
    rec.rows      -> list[RecordingRow]  usable rows in file (= time) order
    rec.report    -> RecordingReport     what was skipped and why; rec.report.summary() is one line
    rows = combine([read_recording(d) for d in dirs])   # several recordings, in order

    RecordingRow: center, left, right (Path | None: resolved image files), steering (normalized,
    -1..1), throttle, brake, speed_mph, row_index (0-based data-line index in its CSV, header
    excluded), line_number (1-based line of the CSV), recording (name of the folder).

Quirks handled (all seen in public recordings):
- no header (the simulator writes none) or a header line (`center,left,right,steering,...`);
- absolute Windows (`C:\\Users\\x\\IMG\\center_...jpg`) or Linux paths of the recording machine,
  or relative `IMG/...` paths: every image is resolved BY FILE NAME against the `IMG/` folder
  beside the CSV (falling back to the path as written, if it exists);
- `, ` separators (comma + space), spaces inside paths, exponents (`7.843922E-05`), a UTF-8 BOM,
  CRLF line ends, blank lines;
- rows whose images are missing: a missing center image drops the row, a missing side image
  becomes None; both are counted in the report, never fatal;
- rows broken by a decimal-comma culture (`0,1234` splits a number in two, so the row has
  more than 7 fields): detected, reported and skipped, never guessed at.
"""
from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

CSV_NAME = "driving_log.csv"
IMG_DIR = "IMG"
CAMERAS = ("center", "left", "right")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
NUMBER_FIELDS = ("steering", "throttle", "brake", "speed_mph")
_TIMESTAMP_RE = re.compile(r"(\d{4})_(\d{2})_(\d{2})_(\d{2})_(\d{2})_(\d{2})_(\d{3})")


class RecordingError(ValueError):
    """The recording cannot be read at all (no CSV, unreadable file)."""


@dataclass(frozen=True)
class RecordingRow:
    center: Path
    left: Path | None
    right: Path | None
    steering: float
    throttle: float
    brake: float
    speed_mph: float
    row_index: int
    line_number: int
    recording: str = ""

    def camera(self, name: str) -> Path | None:
        if name not in CAMERAS:
            raise ValueError(f"camera must be one of {CAMERAS}, got {name!r}")
        return getattr(self, name)


@dataclass
class RecordingReport:
    csv_path: Path
    data_lines: int = 0                 # non-blank lines after the header
    rows_ok: int = 0                    # rows in Recording.rows
    header: bool = False
    missing_center: list[int] = field(default_factory=list)      # row_index of dropped rows
    missing_side: dict[str, int] = field(default_factory=lambda: {"left": 0, "right": 0})
    decimal_comma_rows: list[int] = field(default_factory=list)  # line numbers
    malformed_rows: list[tuple[int, str]] = field(default_factory=list)  # (line number, reason)

    @property
    def rows_skipped(self) -> int:
        return self.data_lines - self.rows_ok

    def summary(self) -> str:
        parts = [f"{self.csv_path}: {self.rows_ok}/{self.data_lines} rows usable"]
        if self.header:
            parts.append("header line skipped")
        if self.missing_center:
            parts.append(f"{len(self.missing_center)} rows without their center image")
        side = sum(self.missing_side.values())
        if side:
            parts.append(f"{side} missing side images (left {self.missing_side['left']}, "
                         f"right {self.missing_side['right']})")
        if self.decimal_comma_rows:
            parts.append(f"{len(self.decimal_comma_rows)} rows broken by a decimal-comma locale "
                         f"(first at line {self.decimal_comma_rows[0]}); re-record with a '.' "
                         f"decimal separator or fix the CSV")
        if self.malformed_rows:
            line, why = self.malformed_rows[0]
            parts.append(f"{len(self.malformed_rows)} malformed rows (line {line}: {why})")
        return "; ".join(parts)

    def to_dict(self) -> dict:
        return {"csv_path": str(self.csv_path), "data_lines": self.data_lines, "rows_ok": self.rows_ok,
                "header": self.header, "missing_center": len(self.missing_center),
                "missing_side": dict(self.missing_side),
                "decimal_comma_rows": len(self.decimal_comma_rows),
                "malformed_rows": len(self.malformed_rows)}


@dataclass
class Recording:
    root: Path                   # folder of the CSV
    rows: list[RecordingRow]
    report: RecordingReport

    @property
    def name(self) -> str:
        return self.root.name

    def __len__(self) -> int:
        return len(self.rows)


def image_file_name(written_path: str) -> str:
    """File name of a path as the recording machine wrote it (Windows or POSIX separators)."""
    return written_path.strip().replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]


def frame_timestamp_s(path: str | Path) -> float | None:
    """Seconds since midnight encoded in a simulator image name (center_2018_07_16_17_11_43_382)."""
    m = _TIMESTAMP_RE.search(Path(path).name)
    if m is None:
        return None
    hh, mm, ss, ms = (int(g) for g in m.groups()[3:])
    return hh * 3600 + mm * 60 + ss + ms / 1000.0


def _find_csv(path: str | Path) -> Path:
    path = Path(path)
    if path.is_dir():
        csv = path / CSV_NAME
        if not csv.is_file():
            raise RecordingError(f"{path} has no {CSV_NAME} (expected a simulator recording folder)")
        return csv
    if path.is_file():
        return path
    raise RecordingError(f"recording not found: {path}")


def _read_text(csv: Path) -> str:
    try:
        raw = csv.read_bytes()
    except OSError as exc:
        raise RecordingError(f"cannot read {csv}: {exc}") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        # Windows recordings of users with accented names can be in the ANSI code page.
        return raw.decode("cp1252", errors="replace")


def _parse_float(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _split_row(line: str) -> tuple[list[str], list[str]] | str:
    """-> (three image paths, number fields) or a reason string for a malformed row.

    Paths end at the third field that ends with an image suffix, so a comma inside a path does
    not shift the columns.
    """
    fields = [f.strip() for f in line.split(",")]
    paths: list[str] = []
    pending: list[str] = []
    i = 0
    while i < len(fields) and len(paths) < 3:
        pending.append(fields[i])
        if fields[i].lower().endswith(IMAGE_SUFFIXES):
            paths.append(",".join(pending))
            pending = []
        i += 1
    if len(paths) < 3:
        return f"expected 3 image paths, found {len(paths)}"
    return paths, fields[i:]


def _looks_like_header(line: str) -> bool:
    first = line.split(",")[0].strip().lower()
    return first in ("center", "centre", "center_image", "img_center") or (
        "steering" in line.lower() and not line.lower().split(",")[0].strip().endswith(IMAGE_SUFFIXES))


class _Resolver:
    """Resolve written image paths by file name against IMG/ beside the CSV."""

    def __init__(self, root: Path):
        self.root = root
        img = root / IMG_DIR
        self.names: dict[str, Path] = {}
        if img.is_dir():
            for p in img.iterdir():
                self.names[p.name] = p

    def resolve(self, written: str) -> Path | None:
        name = image_file_name(written)
        hit = self.names.get(name)
        if hit is not None:
            return hit
        as_written = Path(written.strip())
        if not as_written.is_absolute():
            as_written = self.root / as_written
        return as_written if as_written.is_file() else None


def read_recording(path: str | Path) -> Recording:
    """Read one recording folder (or its CSV). Never raises for bad rows; see Recording.report."""
    csv = _find_csv(path)
    root = csv.parent
    report = RecordingReport(csv_path=csv)
    resolver = _Resolver(root)
    rows: list[RecordingRow] = []
    lines = _read_text(csv).splitlines()
    first_data = True
    row_index = -1
    for line_number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        if first_data:
            first_data = False
            if _looks_like_header(line):
                report.header = True
                continue
        row_index += 1
        report.data_lines += 1
        split = _split_row(line)
        if isinstance(split, str):
            report.malformed_rows.append((line_number, split))
            continue
        paths, numbers = split
        if len(numbers) != len(NUMBER_FIELDS):
            if len(numbers) > len(NUMBER_FIELDS) and all(_parse_float(n) is not None for n in numbers):
                report.decimal_comma_rows.append(line_number)
            else:
                report.malformed_rows.append(
                    (line_number, f"expected {len(NUMBER_FIELDS)} numbers after the paths, got {len(numbers)}"))
            continue
        values = [_parse_float(n) for n in numbers]
        if any(v is None for v in values):
            bad = numbers[values.index(None)]
            report.malformed_rows.append((line_number, f"not a finite number: {bad!r}"))
            continue
        resolved = [resolver.resolve(p) for p in paths]
        if resolved[0] is None:
            report.missing_center.append(row_index)
            continue
        for cam, p in zip(CAMERAS[1:], resolved[1:]):
            if p is None:
                report.missing_side[cam] += 1
        steering, throttle, brake, speed_mph = values
        rows.append(RecordingRow(center=resolved[0], left=resolved[1], right=resolved[2],
                                 steering=steering, throttle=throttle, brake=brake, speed_mph=speed_mph,
                                 row_index=row_index, line_number=line_number, recording=root.name))
    report.rows_ok = len(rows)
    level = logging.WARNING if report.rows_skipped or sum(report.missing_side.values()) else logging.INFO
    log.log(level, "%s", report.summary())
    return Recording(root=root, rows=rows, report=report)


def read_recordings(paths) -> list[Recording]:
    """Read several recordings; raises RecordingError if one has no usable row at all."""
    recs = []
    for p in paths:
        rec = read_recording(p)
        if not rec.rows:
            raise RecordingError(f"no usable rows in {rec.report.csv_path}: {rec.report.summary()}")
        recs.append(rec)
    return recs


def combine(recordings) -> list[RecordingRow]:
    """Rows of several recordings, one after the other (each in its own time order)."""
    return [row for rec in recordings for row in rec.rows]
