"""Check, summarize and assemble simulator recordings; write a training manifest.

    python -m models.data sources [--script] [--json]          the public recordings used for training
    python -m models.data sources --udacity [--script]         the small recordings of data/udacity/
    python -m models.data subset SRC DEST --rows 0:300:2       some rows of a recording, copied exactly
    python -m models.data check REC [REC ...] [--decode all|N]  rows, present and decodable images
    python -m models.data summary REC [REC ...] [--track T] [--json OUT] [--md OUT]
    python -m models.data manifest REC [REC ...] --out M.json [--track T] [--role R] [--driver D]
    python -m models.data paths M.json [--role train|heldout]   recording paths, one a line

Every recording is read with models.recordings.drivelog.read_recording (the one CSV reader). Per
recording: CSV rows, usable rows (center image present and decodable as a 320x160 frame), missing
side images, the steering histogram, the share of exact zeros, the speed profile (percentiles)
and duplicated frames: the same center-image file name, or the same bytes (SHA-1 of the center
JPEG, every row), inside one recording and across recordings. A duplicate that crosses the
train / held-out split is called out: it would leak.

Decoding every image of 80,000 rows x 3 cameras takes minutes on 2 cores, so `--decode N` (the
default, N = 300) decodes N evenly spaced rows' three images per recording and says so; `--decode
all` decodes everything (in --jobs processes). Hashing reads every center JPEG (fast).

Track, driver, repository and split role come from the table of public recordings below when a
folder is named as `python -m models.data sources --script` names it (`NN-owner-folder`), else
from --track / --driver / --role. The manifest is strict JSON (no NaN), recording paths relative
to the manifest's folder when they are inside it.
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import logging
import math
import os
import shutil
import sys
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.core import preprocess
from models.core.preprocess import ImageDecodeError
from models.recordings.drivelog import RecordingError, frame_timestamp_s, read_recording

log = logging.getLogger("models.recordings.data")

MANIFEST_FORMAT = "laksnet-recordings-manifest/1"
ROLES = ("train", "heldout")
HIST_EDGES = [round(x, 1) for x in np.linspace(-1.0, 1.0, 21)]
SPEED_PERCENTILES = (5, 25, 50, 75, 95)
DEFAULT_DECODE_SAMPLE = 300


@dataclass(frozen=True)
class PublicSource:
    number: int
    repo: str           # owner/name on GitHub
    commit: str
    folder: str         # inside the repository ("." = its root)
    track: str
    input: str
    role: str           # train | heldout (leave-drivers-out)
    notes: str = ""

    @property
    def driver(self) -> str:
        return self.repo.split("/")[0]

    @property
    def name(self) -> str:
        """The folder under data/public/: NN-owner-folder (the repository name for the root)."""
        tail = self.repo.split("/")[1] if self.folder == "." else self.folder.strip("/").replace("/", "_")
        return f"{self.number:02d}-{self.driver}-{tail}"


# Checked public recordings (no Git LFS pointers, no shared frames); the split holds whole drivers out.
PUBLIC_SOURCES: tuple[PublicSource, ...] = (
    PublicSource(1, "davista123/track", "239ddde003cd918f9a28f77e1b51233ee10b7d65", "training_data", "lake",
                 "mouse/smoothed", "heldout", "shadows (higher graphics setting)"),
    PublicSource(2, "AmanGarg1999/Track", "0802fb263fab4ae418c4765c755b745e11eb432c", ".", "lake",
                 "mouse/smoothed", "train", "shadows; speeds up to 60 mph (a self-built simulator)"),
    PublicSource(3, "rmunoz78/Self_Driving_Car_Data", "929e57519c48c19d88ee36543f71047c3d819413", "Track_1", "lake",
                 "analog (joystick)", "train", "almost no exact zeros"),
    PublicSource(4, "Alexeyyy/sdr-training-data", "31f81bb96c62cd2d1cf3e1d9ac28591838ff5351", ".", "lake",
                 "mouse/smoothed", "heldout"),
    PublicSource(5, "GKPr0/Autonomous-Robots-Self-Driving-Car-Simulation", "4b25a815f7d683ca7b2767e8788ac9a7010525c2",
                 "Data", "lake", "mouse/smoothed", "train", "Linux/macOS absolute paths"),
    PublicSource(6, "barbosa-wellington/ISY503_Assessment3", "784137a5d9da4431be11b37ddb5167eeed2675c7", "data",
                 "lake", "mouse/smoothed", "train"),
    PublicSource(7, "b-sh/CarND-Behavioral-Cloning-P3", "0a76c37c3fea77fc1c0ddcadeb349073b0c510bc",
                 "track1_stay_center", "lake", "mouse/smoothed", "heldout", "2017 simulator build"),
    PublicSource(7, "b-sh/CarND-Behavioral-Cloning-P3", "0a76c37c3fea77fc1c0ddcadeb349073b0c510bc",
                 "track1_recover", "lake", "mouse/smoothed", "heldout", "2017 simulator build; recovery driving"),
    PublicSource(7, "b-sh/CarND-Behavioral-Cloning-P3", "0a76c37c3fea77fc1c0ddcadeb349073b0c510bc",
                 "track1_curves", "lake", "mouse/smoothed", "heldout", "2017 simulator build; curves"),
    PublicSource(8, "nicholas-necyk/self-driving-car-project", "9b1225b533e56ed0e2854924d1c417d9ab3fddad", "track1",
                 "lake", "keyboard", "train", "bare file names in the CSV"),
    PublicSource(9, "Abdullahfoysal/car-training-data", "a2bbf9ef090a1f5d92681c0b22e7f2193598308e", ".", "lake",
                 "mouse/smoothed", "train"),
    PublicSource(10, "Alizzie/ST_CA2", "b062e2c27b1ecd14b69705dd70589dbf9933530d", "Data", "lake", "keyboard",
                 "train"),
    PublicSource(11, "AlejandroTS99/Track", "33020177853ba14de4f16e229339e7b50fd4970f", ".", "lake",
                 "mouse/smoothed", "train"),
    PublicSource(12, "0xR4Y/Track", "e6689811b65daf7a19e4ca39651962bf111ecd5c", ".", "lake", "keyboard", "heldout"),
    PublicSource(13, "nicholas-necyk/self-driving-car-project", "9b1225b533e56ed0e2854924d1c417d9ab3fddad", "track2",
                 "jungle", "keyboard", "train", "shadows"),
    PublicSource(14, "rmunoz78/Self_Driving_Car_Data", "929e57519c48c19d88ee36543f71047c3d819413", "Track_2",
                 "jungle", "analog (joystick)", "train"),
    PublicSource(15, "b-sh/CarND-Behavioral-Cloning-P3", "0a76c37c3fea77fc1c0ddcadeb349073b0c510bc", "track2_new",
                 "jungle", "mouse/smoothed", "heldout", "2017 simulator build"),
    PublicSource(16, "Amrita248/Mycar", "0a3adc9acfc1bef92384a902b931c3308dbf02bd", ".", "jungle", "keyboard",
                 "heldout", "small"),
)
SOURCES_BY_NAME = {s.name: s for s in PUBLIC_SOURCES}
HELDOUT_DRIVERS = tuple(sorted({s.driver for s in PUBLIC_SOURCES if s.role == "heldout"}))


TRACKS = ("lake", "jungle")   # the Unity simulator's two tracks, as track_of_recording names them


def track_of_recording(name: str) -> str:
    """'lake' or 'jungle': a public recording's track (PUBLIC_SOURCES), else by its name."""
    src = SOURCES_BY_NAME.get(name)
    if src is not None:
        return src.track
    return "jungle" if "jungle" in name else "lake"


def balanced_tracks(samples: list) -> list:
    """Training samples (anything with a `.recording` name) with each smaller track's repeated
    round(largest / its size) times, so that every track weighs about the same in an epoch; the
    order within a track is kept. One track: unchanged."""
    by: dict[str, list] = {}
    for s in samples:
        by.setdefault(track_of_recording(s.recording), []).append(s)
    if len(by) < 2:
        return list(samples)
    most = max(len(v) for v in by.values())
    out = []
    for v in by.values():
        out += v * max(1, round(most / len(v)))
    log.info("balanced tracks: %s", ", ".join(f"{t} {len(v)} x {max(1, round(most / len(v)))}" for t, v in by.items()))
    return out


@dataclass(frozen=True)
class SubsetSource:
    """A recording under data/udacity/: every `step`-th row of rows [start, stop) of a public
    recording, its CSV lines unchanged and its images copied byte for byte."""
    name: str           # folder under data/udacity/
    repo: str
    commit: str
    folder: str         # the recording inside the repository ("." = its root)
    start: int
    stop: int
    step: int
    source_rows: int    # rows of the whole public recording
    track: str

    @property
    def rows(self) -> int:
        return len(range(self.start, self.stop, self.step))


# The project's small real recordings (training and checks of the earlier checkpoints, the README's
# Train / Evaluate / Table 2 examples): three more drivers, none of them in PUBLIC_SOURCES.
UDACITY_SUBSETS: tuple[SubsetSource, ...] = (
    SubsetSource("lake_a", "rslim087a/track", "e4f169f056a1c98179db25b76b8b7e4f524e005e", ".",
                 0, 4053, 2, 4053, "lake"),
    SubsetSource("jungle_a_1200", "AVMktl/udacity-car-simulator-data", "959d9381bf24a61472d3899d57637e79a81fa4e4",
                 ".", 2000, 3200, 1, 7495, "jungle"),
    SubsetSource("lake_w_150", "WyckliffeAluga/sdc-training-datasets", "3063898e83161e94deb26b789d5fadfbb11bd9bf",
                 "data", 0, 300, 2, 613, "lake"),
)


def _clone_lines(repo: str, commit: str, clones: str, seen: set, url_base: str = "https://github.com/") -> list[str]:
    clone = f"{clones}/{repo.replace('/', '+')}"
    if repo in seen:
        return []
    seen.add(repo)
    return [f"git clone -q {url_base}{repo} {clone} && git -C {clone} checkout -q {commit}"]


def rebuild_script(dest: str = "data/public", clones: str = "data/clones") -> str:
    """Shell commands that rebuild `dest` from git clones of the public repositories."""
    lines = ["set -e", f"mkdir -p {clones} {dest}"]
    seen: set = set()
    for s in PUBLIC_SOURCES:
        lines += _clone_lines(s.repo, s.commit, clones, seen)
    for s in PUBLIC_SOURCES:
        clone = f"{clones}/{s.repo.replace('/', '+')}"
        out = f"{dest}/{s.name}"
        if s.folder == ".":
            lines.append(f"mkdir -p {out} && cp -r {clone}/IMG {clone}/driving_log.csv {out}/")
        else:
            lines.append(f"cp -r {clone}/{s.folder} {out}")
    return "\n".join(lines) + "\n"


def udacity_script(dest: str = "data/udacity", clones: str = "data/clones",
                   subsets: tuple[SubsetSource, ...] = UDACITY_SUBSETS, url_base: str = "https://github.com/") -> str:
    """Shell commands that rebuild the small recordings under `dest` (UDACITY_SUBSETS): git clone
    + checkout of the pinned commit, then `python -m models.data subset` takes the rows."""
    lines = ["set -e",
             "# the Python that has this project installed: $PYTHON, else .venv/bin/python, else python3",
             'PY="${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}"',
             f"mkdir -p {clones} {dest}"]
    seen: set = set()
    for s in subsets:
        lines += _clone_lines(s.repo, s.commit, clones, seen, url_base)
    for s in subsets:
        clone = f"{clones}/{s.repo.replace('/', '+')}"
        src = clone if s.folder == "." else f"{clone}/{s.folder}"
        lines.append(f'"$PY" -m models.data subset {src} {dest}/{s.name} --rows {s.start}:{s.stop}:{s.step} '
                     f"--expect-source-rows {s.source_rows}")
    return "\n".join(lines) + "\n"


def _image_name(field: str) -> str:
    """The file name of a CSV image field, whatever the recording machine's path style."""
    return field.strip().replace("\\", "/").rsplit("/", 1)[-1]


def subset_recording(src: str | Path, dest: str | Path, start: int, stop: int, step: int = 1,
                     expect_source_rows: int | None = None) -> int:
    """Copy rows [start:stop:step] of the recording `src` (driving_log.csv + IMG/) to `dest`: the
    CSV lines byte for byte (a missing final newline added), the center, left and right images
    they name copied byte for byte into dest/IMG/. Returns the number of rows written.
    Refuses (ValueError) a source with another row count than expected, a missing image, or a
    `dest` that already holds a different recording."""
    src, dest = Path(src), Path(dest)
    csv_path = src / "driving_log.csv"
    if not csv_path.is_file():
        raise ValueError(f"{src}: no driving_log.csv (not a recording folder)")
    lines = csv_path.read_bytes().splitlines(keepends=True)
    if expect_source_rows is not None and len(lines) != expect_source_rows:
        raise ValueError(f"{csv_path}: {len(lines)} rows, expected {expect_source_rows} (another commit?)")
    chosen = [ln if ln.endswith(b"\n") else ln + b"\n" for ln in lines[start:stop:step]]
    if not chosen:
        raise ValueError(f"{csv_path}: rows {start}:{stop}:{step} select nothing ({len(lines)} rows)")
    images = []
    for i, ln in enumerate(chosen):
        fields = ln.decode("utf-8", errors="replace").split(",")
        if len(fields) < 7:
            raise ValueError(f"{csv_path}: row {start + i * step} has {len(fields)} fields, expected 7")
        for f in fields[:3]:
            name = _image_name(f)
            if not (src / "IMG" / name).is_file():
                raise ValueError(f"{src}/IMG/{name}: missing (row {start + i * step})")
            images.append(name)
    out_csv = dest / "driving_log.csv"
    if out_csv.exists() and out_csv.read_bytes() != b"".join(chosen):
        raise ValueError(f"{dest} already holds another recording; remove it first")
    (dest / "IMG").mkdir(parents=True, exist_ok=True)
    for name in images:
        shutil.copyfile(src / "IMG" / name, dest / "IMG" / name)
    tmp = out_csv.with_suffix(".csv.tmp")
    tmp.write_bytes(b"".join(chosen))
    os.replace(tmp, out_csv)          # the CSV last: a folder with a CSV is complete
    return len(chosen)


# --------------------------------------------------------------------------- measuring
def _decode_check(paths: list[str]) -> list[tuple[str, str]]:
    """(path, reason) for every image that is not a decodable 320x160 frame."""
    bad = []
    for p in paths:
        try:
            preprocess.check_frame(preprocess.decode_jpeg(Path(p).read_bytes()))
        except (ImageDecodeError, OSError) as exc:
            bad.append((p, str(exc)))
    return bad


def _run_decode_checks(jobs: list[list[str]], workers: int) -> list[list[tuple[str, str]]]:
    if workers <= 1 or sum(map(len, jobs)) < 2000:
        return [_decode_check(j) for j in jobs]
    # split each recording's list into chunks so both cores stay busy
    chunks, owners = [], []
    for k, j in enumerate(jobs):
        for i in range(0, len(j), 2000):
            chunks.append(j[i:i + 2000])
            owners.append(k)
    out: list[list[tuple[str, str]]] = [[] for _ in jobs]
    with ProcessPoolExecutor(max_workers=workers) as ex:
        for k, bad in zip(owners, ex.map(_decode_check, chunks)):
            out[k].extend(bad)
    return out


def _sha1(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest()


def _round(x, nd=4):
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def steering_stats(values: np.ndarray) -> dict:
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {"rows": 0}
    counts, _ = np.histogram(np.clip(v, -1.0, 1.0), bins=HIST_EDGES)
    return {
        "rows": int(v.size),
        "zero_share": _round(float(np.mean(v == 0.0))),
        "mean": _round(float(v.mean())), "mean_abs": _round(float(np.abs(v).mean())),
        "std": _round(float(v.std())),
        "full_lock_share": _round(float(np.mean(np.abs(v) >= 0.999))),
        "left_share": _round(float(np.mean(v < 0))), "right_share": _round(float(np.mean(v > 0))),
        "histogram": {"edges": HIST_EDGES, "counts": [int(c) for c in counts]},
    }


def speed_stats(values: np.ndarray) -> dict:
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {}
    out = {f"p{q}": _round(float(np.percentile(v, q)), 2) for q in SPEED_PERCENTILES}
    out["max"] = _round(float(v.max()), 2)
    out["mean"] = _round(float(v.mean()), 2)
    out["below_5mph_share"] = _round(float(np.mean(v < 5.0)))
    return out


def _duration(rows) -> dict:
    ts = [frame_timestamp_s(r.center) for r in rows]
    ts = [t for t in ts if t is not None]
    if len(ts) < 2:
        return {}
    d = np.diff(np.array(ts))
    d = d[(d > 0) & (d < 5)]          # gaps between sessions and midnight wraps are not driving time
    return {"driving_s": _round(float(d.sum()), 1),
            "median_frame_interval_ms": _round(float(np.median(d)) * 1000, 1) if d.size else None}


@dataclass
class RecordingInfo:
    path: Path
    name: str
    source: PublicSource | None
    track: str
    driver: str
    role: str
    summary: dict
    center_names: list[str]
    center_hashes: list[str]


def _describe(path: Path, decode: str, track: str | None, driver: str | None, role: str | None,
              hash_centers: bool = True) -> tuple[RecordingInfo, list[str]]:
    rec = read_recording(path)
    name = rec.root.name
    src = SOURCES_BY_NAME.get(name)
    rows = rec.rows
    rep = rec.report
    if decode == "all":
        idx = list(range(len(rows)))
    else:
        n = int(decode)
        idx = sorted(set(np.linspace(0, len(rows) - 1, min(n, len(rows))).round().astype(int).tolist())) if rows else []
    decode_paths = [str(p) for i in idx for p in (rows[i].center, rows[i].left, rows[i].right) if p is not None]
    info = RecordingInfo(
        path=rec.root, name=name, source=src,
        track=track or (src.track if src else "unknown"),
        driver=driver or (src.driver if src else "unknown"),
        role=role or (src.role if src else "train"),
        summary={
            "csv_rows": rep.data_lines, "rows_with_center": rep.rows_ok,
            "missing_center": len(rep.missing_center), "missing_side": dict(rep.missing_side),
            "header": rep.header, "decimal_comma_rows": len(rep.decimal_comma_rows),
            "malformed_rows": len(rep.malformed_rows),
            "steering": steering_stats([r.steering for r in rows]),
            "speed_mph": speed_stats([r.speed_mph for r in rows]),
            "throttle_mean": _round(float(np.mean([r.throttle for r in rows]))) if rows else None,
            **_duration(rows),
        },
        center_names=[r.center.name for r in rows],
        center_hashes=[_sha1(r.center) for r in rows] if hash_centers else [],
    )
    info.summary["decode_check"] = {"mode": "all" if decode == "all" else f"sample of {len(idx)} rows",
                                    "rows_checked": len(idx), "images_checked": len(decode_paths)}
    return info, decode_paths


def describe(paths, decode: str = str(DEFAULT_DECODE_SAMPLE), track: str | None = None, driver: str | None = None,
             role: str | None = None, jobs: int | None = None) -> list[RecordingInfo]:
    """Read and measure every recording; fills summary['usable_rows'] and the decode failures."""
    infos, decode_jobs = [], []
    for p in paths:
        info, dp = _describe(Path(p), decode, track, driver, role)
        infos.append(info)
        decode_jobs.append(dp)
    results = _run_decode_checks(decode_jobs, jobs or os.cpu_count() or 1)
    for info, bad in zip(infos, results):
        dc = info.summary["decode_check"]
        dc["failures"] = len(bad)
        dc["failed_examples"] = [{"file": Path(p).name, "reason": r} for p, r in bad[:5]]
        bad_names = {Path(p).name for p, _ in bad}
        bad_centers = sum(1 for n in info.center_names if n in bad_names)
        dc["failed_center_images"] = bad_centers
        # usable = center present and (where checked) decodable
        info.summary["usable_rows"] = info.summary["rows_with_center"] - bad_centers
        info.summary["usable_rows_exact"] = dc["mode"] == "all"
    return infos


def find_duplicates(infos: list[RecordingInfo]) -> dict:
    """Center frames that appear twice: by file name and by SHA-1, inside and across recordings."""
    out: dict = {"within": {}, "across": {"by_name": [], "by_hash": []}, "split_leaks": []}
    for kind, attr in (("by_name", "center_names"), ("by_hash", "center_hashes")):
        where: dict[str, set[int]] = defaultdict(set)
        for k, info in enumerate(infos):
            seen: dict[str, int] = defaultdict(int)
            for key in getattr(info, attr):
                seen[key] += 1
                where[key].add(k)
            out["within"].setdefault(info.name, {})[kind] = sum(c - 1 for c in seen.values() if c > 1)
        pairs: dict[tuple[int, int], int] = defaultdict(int)
        for ks in where.values():
            if len(ks) > 1:
                ks = sorted(ks)
                for i in range(len(ks)):
                    for j in range(i + 1, len(ks)):
                        pairs[(ks[i], ks[j])] += 1
        for (i, j), n in sorted(pairs.items()):
            a, b = infos[i], infos[j]
            item = {"a": a.name, "b": b.name, "frames": n}
            out["across"][kind].append(item)
            if a.role != b.role:
                out["split_leaks"].append({**item, "kind": kind})
    for k, info in enumerate(infos):
        info.summary["duplicates"] = {
            "within_by_name": out["within"][info.name]["by_name"],
            "within_by_hash": out["within"][info.name]["by_hash"],
            "across_by_name": sum(x["frames"] for x in out["across"]["by_name"] if info.name in (x["a"], x["b"])),
            "across_by_hash": sum(x["frames"] for x in out["across"]["by_hash"] if info.name in (x["a"], x["b"])),
        }
    return out


# --------------------------------------------------------------------------- manifest
def _rel(path: Path, base: Path) -> str:
    try:
        return str(path.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(path.resolve())


def build_manifest(infos: list[RecordingInfo], duplicates: dict, base: Path) -> dict:
    recs = []
    for info in infos:
        s = info.source
        recs.append({
            "name": info.name, "path": _rel(info.path, base), "driver": info.driver, "track": info.track,
            "role": info.role, "rows": info.summary["usable_rows"],
            "source": None if s is None else {"number": s.number, "repository": f"https://github.com/{s.repo}",
                                               "commit": s.commit, "folder": s.folder, "input": s.input,
                                               "notes": s.notes},
            "summary": info.summary,
        })
    totals = {}
    for role in ROLES:
        sel = [r for r in recs if r["role"] == role]
        totals[role] = {"recordings": len(sel), "rows": sum(r["rows"] for r in sel),
                        "drivers": sorted({r["driver"] for r in sel}),
                        "rows_by_track": {t: sum(r["rows"] for r in sel if r["track"] == t)
                                          for t in sorted({r["track"] for r in sel})}}
    drivers_both = sorted(set(totals["train"]["drivers"]) & set(totals["heldout"]["drivers"]))
    return {
        "format": MANIFEST_FORMAT,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "split": {"method": "leave-drivers-out",
                  "heldout_drivers": totals["heldout"]["drivers"],
                  "drivers_in_both_roles": drivers_both,
                  "duplicate_frames_across_roles": len(duplicates["split_leaks"])},
        "totals": totals,
        "recordings": recs,
        "duplicates": duplicates,
    }


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(obj, indent=1, allow_nan=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text + "\n")
    os.replace(tmp, path)


def read_manifest(path: str | Path) -> dict:
    path = Path(path)
    m = json.loads(path.read_text(), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(f"not strict JSON: {c}")))
    if m.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"{path} is not a recordings manifest ({MANIFEST_FORMAT})")
    return m


def manifest_paths(path: str | Path, role: str | None = None, track: str | None = None) -> list[Path]:
    """Recording folders of a manifest (of one role / track), resolved against its folder."""
    path = Path(path)
    m = read_manifest(path)
    out = []
    for r in m["recordings"]:
        if (role is None or r["role"] == role) and (track is None or r["track"] == track):
            p = Path(r["path"])
            out.append(p if p.is_absolute() else path.parent / p)
    return out


# --------------------------------------------------------------------------- printing
def summary_markdown(infos: list[RecordingInfo], duplicates: dict) -> str:
    head = ("| recording | driver | track | role | CSV rows | usable | missing side | decode checked / failed "
            "| zeros % | mean abs steer | speed p50 / p95 mph | dup within (name / hash) | dup across (name / hash) |")
    lines = [head, "|" + "---|" * 13]
    for info in infos:
        s = info.summary
        d = s["duplicates"]
        dc = s["decode_check"]
        lines.append(
            f"| {info.name} | {info.driver} | {info.track} | {info.role} | {s['csv_rows']:,} | {s['usable_rows']:,} "
            f"| {sum(s['missing_side'].values())} | {dc['images_checked']:,} / {dc['failures']} "
            f"| {100 * (s['steering'].get('zero_share') or 0):.1f} | {s['steering'].get('mean_abs', 0):.3f} "
            f"| {s['speed_mph'].get('p50', 0):.1f} / {s['speed_mph'].get('p95', 0):.1f} "
            f"| {d['within_by_name']} / {d['within_by_hash']} | {d['across_by_name']} / {d['across_by_hash']} |")
    for role in ROLES:
        sel = [i for i in infos if i.role == role]
        if sel:
            lines.append(f"\n{role}: {len(sel)} recordings, {sum(i.summary['usable_rows'] for i in sel):,} usable rows, "
                         f"drivers {', '.join(sorted({i.driver for i in sel}))}")
    if duplicates["split_leaks"]:
        lines.append("\nDUPLICATES ACROSS THE SPLIT: " + "; ".join(
            f"{x['a']} / {x['b']}: {x['frames']} frames ({x['kind']})" for x in duplicates["split_leaks"]))
    return "\n".join(lines) + "\n"


def _histogram_line(st: dict) -> str:
    counts = st["histogram"]["counts"]
    total = max(1, sum(counts))
    return " ".join(f"{100 * c / total:.0f}" for c in counts)


# --------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m models.data", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("sources", help="the public recordings used for training")
    s.add_argument("--script", action="store_true", help="print the shell commands that rebuild data/public")
    s.add_argument("--udacity", action="store_true",
                   help="the small recordings of data/udacity/ (lake_a, jungle_a_1200, lake_w_150) instead")
    s.add_argument("--dest", default=None, help="default data/public (data/udacity with --udacity)")
    s.add_argument("--clones", default="data/clones")
    s.add_argument("--json", action="store_true")

    def common(q):
        q.add_argument("recordings", nargs="+", help="recording folders (driving_log.csv + IMG/)")
        q.add_argument("--decode", default=str(DEFAULT_DECODE_SAMPLE),
                       help="'all', or decode the 3 images of this many evenly spaced rows per recording")
        q.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="processes for decoding")
        q.add_argument("--track", default=None, help="track of recordings not in the public table (lake, jungle)")
        q.add_argument("--driver", default=None, help="driver of recordings not in the public table")
        q.add_argument("--role", choices=ROLES, default=None, help="split role of recordings not in the table")

    c = sub.add_parser("check", help="rows, present and decodable images")
    common(c)
    c.add_argument("--json", default=None, help="write the per-recording numbers here")
    m = sub.add_parser("summary", help="check + steering, speed and duplicates")
    common(m)
    m.add_argument("--json", default=None)
    m.add_argument("--md", default=None, help="write the table as markdown")
    f = sub.add_parser("manifest", help="summary + write a manifest JSON")
    common(f)
    f.add_argument("--out", required=True)
    f.add_argument("--md", default=None)
    f.add_argument("--allow-split-leaks", action="store_true",
                   help="write the manifest even when a frame appears in both a train and a held-out recording")
    sb = sub.add_parser("subset", help="copy some rows of a recording: CSV lines unchanged, images byte for byte")
    sb.add_argument("source", help="recording folder (driving_log.csv + IMG/)")
    sb.add_argument("dest")
    sb.add_argument("--rows", required=True, metavar="START:STOP[:STEP]", help="rows as a Python slice, 0-based")
    sb.add_argument("--expect-source-rows", type=int, default=None, help="refuse a source with another row count")
    pa = sub.add_parser("paths", help="recording folders of a manifest, one a line")
    pa.add_argument("manifest")
    pa.add_argument("--role", choices=ROLES, default=None)
    pa.add_argument("--track", default=None)
    p.add_argument("--log-level", default="WARNING")
    return p


def _parse_rows(text: str) -> tuple[int, int, int]:
    parts = text.split(":")
    if len(parts) not in (2, 3) or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"--rows wants START:STOP[:STEP] (non-negative integers), got {text!r}")
    start, stop, step = (int(p) for p in (parts + ["1"])[:3])
    if step < 1 or stop <= start:
        raise ValueError(f"--rows {text}: needs STOP > START and STEP >= 1")
    return start, stop, step


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    try:
        return _main(args)
    except (RecordingError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _main(args) -> int:
    if args.cmd == "sources":
        if args.udacity:
            if args.script:
                sys.stdout.write(udacity_script(args.dest or "data/udacity", args.clones))
            elif args.json:
                print(json.dumps([{**s.__dict__, "rows": s.rows} for s in UDACITY_SUBSETS], indent=1))
            else:
                for s in UDACITY_SUBSETS:
                    print(f"{s.name:14s} {s.rows:5d} rows: {s.start}:{s.stop}:{s.step} of {s.source_rows} of "
                          f"{s.repo}@{s.commit[:8]}:{s.folder}  {s.track}")
        elif args.script:
            sys.stdout.write(rebuild_script(args.dest or "data/public", args.clones))
        elif args.json:
            print(json.dumps([{**s.__dict__, "driver": s.driver, "name": s.name} for s in PUBLIC_SOURCES], indent=1))
        else:
            for s in PUBLIC_SOURCES:
                print(f"{s.number:2d} {s.name:48s} {s.repo}@{s.commit[:8]}:{s.folder}  {s.track} {s.input} {s.role}")
        return 0
    if args.cmd == "subset":
        start, stop, step = _parse_rows(args.rows)
        n = subset_recording(args.source, args.dest, start, stop, step, args.expect_source_rows)
        print(f"{args.dest}: {n} rows ({args.rows} of {args.source})")
        return 0
    if args.cmd == "paths":
        for p in manifest_paths(args.manifest, args.role, args.track):
            print(p)
        return 0
    if args.decode != "all" and not args.decode.isdigit():
        raise ValueError(f"--decode wants 'all' or a number of rows, got {args.decode!r}")
    infos = describe(args.recordings, args.decode, args.track, args.driver, args.role, args.jobs)
    duplicates = find_duplicates(infos)
    if args.cmd == "check":
        for i in infos:
            s, dc = i.summary, i.summary["decode_check"]
            print(f"{i.name}: {s['csv_rows']} CSV rows, {s['usable_rows']} usable "
                  f"({s['missing_center']} without center image, {sum(s['missing_side'].values())} missing side "
                  f"images, {s['malformed_rows'] + s['decimal_comma_rows']} bad lines); decoded "
                  f"{dc['images_checked']} images ({dc['mode']}): {dc['failures']} failed")
        if args.json:
            write_json(Path(args.json), {i.name: i.summary for i in infos})
        return 0 if all(i.summary["usable_rows"] for i in infos) else 1
    md = summary_markdown(infos, duplicates)
    print(md, end="")
    for i in infos:
        print(f"{i.name} steering histogram % ({HIST_EDGES[0]}..{HIST_EDGES[-1]}, 0.1 bins): "
              f"{_histogram_line(i.summary['steering'])}")
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(md)
    if args.cmd == "summary":
        if args.json:
            write_json(Path(args.json), {"recordings": {i.name: i.summary for i in infos}, "duplicates": duplicates})
        return 0
    out = Path(args.out)
    manifest = build_manifest(infos, duplicates, out.parent)
    if duplicates["split_leaks"] and not args.allow_split_leaks:
        print("error: frames appear in both train and held-out recordings (see above); move the recordings "
              "or pass --allow-split-leaks", file=sys.stderr)
        return 1
    write_json(out, manifest)
    print(f"wrote {out}: train {manifest['totals']['train']['rows']:,} rows in "
          f"{manifest['totals']['train']['recordings']} recordings, held out "
          f"{manifest['totals']['heldout']['rows']:,} rows in {manifest['totals']['heldout']['recordings']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
