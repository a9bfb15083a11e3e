"""Disk-backed decode-once cache of preprocessed model images (memory-mapped uint8 arrays).

Every camera JPEG goes once through the project's one decoder and crop/resize
(`models.core.preprocess.decode_jpeg` + `crop_resize`), and the uint8 (h, w, 3) result is kept on disk,
keyed by the preprocessing spec and the SHA-1 of the JPEG's bytes. The second epoch, and the
second run, read no JPEG at all: a small database remembers each file's hash by (path, size,
modification time), and the frames are read back from memory-mapped arrays (the operating
system's page cache keeps the hot ones in RAM; nothing is turned into float until the batch).

    cache = FrameCache("~/.cache/laksnet/frames", spec)
    store, ok = cache.load(paths)        # store[i] -> uint8 (h, w, 3); ok[i] False: unreadable image
    store.take(np.flatnonzero(ok))       # a FrameStore over the good ones

Layout under the cache folder:

    filehashes.sqlite                    (path, size, mtime_ns) -> sha1 of the file's bytes
    <spec key>/spec.json                 the preprocessing spec, cache format and decoder version
    <spec key>/<shard>.u8                raw uint8 frames, N x h x w x 3, no header
    <spec key>/<shard>.json              the shard's index: frame hashes in row order, shape, CRC-32
    <spec key>/.lock                     the lock writers hold

The spec key is a hash of the spec's fields, the cache format and the OpenCV version (another
decoder may decode a JPEG a little differently), so a different crop, size or color space never
reads another's frames.

Safety:
- Atomic: a shard's data and index are written to temporary files, flushed to disk, then renamed;
  the index is renamed last and is the commit point. A crash leaves either a complete shard or
  leftovers that the next writer deletes (an index with no data, data with no index, temporary
  files). Frames are written in shards of `shard_frames`, so an interrupted first build keeps
  what it finished.
- Several processes (torchrun ranks, two trainings): every scan, check and write happens under
  an exclusive `flock` on `<spec key>/.lock`. Missing frames are split into chunks of
  `shard_frames`; a process claims a chunk under the lock (a `claim-*.json` naming its pid),
  decodes it without the lock and commits it under the lock, so ranks decode different chunks in
  parallel and never the same frame twice; a claim whose process has died is removed. The hash
  database is SQLite (transactions, a busy timeout).
- Verified on open: a shard is used only if its index parses, its format, spec key and shape
  match and the data file has exactly the right size; with verify="full" (the default) the
  CRC-32 of the whole data file must match too (about 2 GB/s). A shard that fails is logged,
  deleted and its frames decoded again.
- Images that cannot be decoded are remembered by hash (with the reason), so they are not
  decoded again either; unreadable files (OSError) are reported every run.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import socket
import sqlite3
import time
import uuid
import zlib
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from models.core import preprocess
from models.core.preprocess import ImageDecodeError, PreprocessSpec

try:  # POSIX; elsewhere the atomic renames still keep the cache whole, but builds are not serialized
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None

log = logging.getLogger(__name__)

CACHE_FORMAT = 1
DEFAULT_SHARD_FRAMES = 8192
VERIFY_MODES = ("full", "quick")
_CHUNK = 64 << 20
CLAIM_STALE_S = 3600.0     # a claim older than this is ignored (its process hung or lives on another host)
CLAIM_POLL_S = 0.25
_VERIFIED: dict[tuple, dict] = {}     # shards this process has checked (keyed by inode, size, mtime)


def default_cache_dir() -> Path:
    """$LAKSNET_CACHE_DIR, else $XDG_CACHE_HOME/laksnet/frames, else ~/.cache/laksnet/frames."""
    env = os.environ.get("LAKSNET_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "laksnet" / "frames"


def spec_key(spec: PreprocessSpec) -> str:
    """Folder name for one preprocessing spec (+ cache format + decoder version)."""
    text = json.dumps(_spec_identity(spec), sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def _spec_identity(spec: PreprocessSpec) -> dict:
    return {"format": CACHE_FORMAT, "spec": spec.to_dict(), "decoder": f"opencv {cv2.__version__}"}


def file_sha1(data: bytes) -> str:
    return hashlib.sha1(data).hexdigest()


def _read_bytes(path: Path) -> bytes:
    """Every JPEG read of this module goes through here (tests count the calls)."""
    with open(path, "rb") as f:
        return f.read()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _crc32_file(path: Path) -> int:
    crc = 0
    with open(path, "rb") as f:
        while True:
            block = f.read(_CHUNK)
            if not block:
                return crc
            crc = zlib.crc32(block, crc)


def fsync_dir(path: Path) -> None:
    """fsync a folder (after a rename into it), ignoring file systems that refuse it."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".tmp-{os.getpid()}-{uuid.uuid4().hex}-{path.name}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


class CacheError(RuntimeError):
    """The cache folder cannot be used (not writable, not a folder)."""


class _HashDB:
    """(path, size, mtime_ns) -> sha1, in SQLite (safe for several processes)."""

    def __init__(self, path: Path):
        self.path = path
        self.conn = sqlite3.connect(str(path), timeout=120.0)
        self.conn.execute("CREATE TABLE IF NOT EXISTS files (path TEXT PRIMARY KEY, size INTEGER, "
                          "mtime_ns INTEGER, sha1 TEXT)")
        self.conn.commit()

    def lookup(self, keys: list[tuple[str, int, int]]) -> list[str | None]:
        out: list[str | None] = []
        cur = self.conn.cursor()
        for path, size, mtime_ns in keys:
            row = cur.execute("SELECT size, mtime_ns, sha1 FROM files WHERE path = ?", (path,)).fetchone()
            out.append(row[2] if row is not None and row[0] == size and row[1] == mtime_ns else None)
        return out

    def store(self, entries: list[tuple[str, int, int, str]]) -> None:
        if entries:
            with self.conn:
                self.conn.executemany("INSERT OR REPLACE INTO files (path, size, mtime_ns, sha1) VALUES (?, ?, ?, ?)",
                                      entries)

    def close(self) -> None:
        self.conn.close()


class FrameStore:
    """Frames by index over memory-mapped shards: store[i] -> uint8 (h, w, 3) (a copy)."""

    def __init__(self, shard_paths: list[Path], hw: tuple[int, int], shard_rows: list[int],
                 shard_ids: np.ndarray, rows: np.ndarray):
        self.shard_paths = [Path(p) for p in shard_paths]
        self.hw = tuple(hw)
        self.shard_rows = list(shard_rows)
        self.shard_ids = np.asarray(shard_ids, np.int32)
        self.rows = np.asarray(rows, np.int64)
        self._maps: list[np.ndarray] | None = None

    def _open(self) -> list[np.ndarray]:
        if self._maps is None:
            h, w = self.hw
            self._maps = [np.memmap(p, np.uint8, "r", shape=(n, h, w, 3)) if n else np.zeros((0, h, w, 3), np.uint8)
                          for p, n in zip(self.shard_paths, self.shard_rows)]
        return self._maps

    def __len__(self) -> int:
        return int(self.rows.size)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (len(self), self.hw[0], self.hw[1], 3)

    @property
    def dtype(self):
        return np.dtype(np.uint8)

    @property
    def nbytes(self) -> int:
        return len(self) * self.hw[0] * self.hw[1] * 3

    def __getitem__(self, i: int) -> np.ndarray:
        i = int(i)
        if i < 0:
            i += len(self)
        return np.array(self._open()[self.shard_ids[i]][self.rows[i]])

    def take(self, indices) -> "FrameStore":
        idx = np.asarray(indices, np.int64)
        return FrameStore(self.shard_paths, self.hw, self.shard_rows, self.shard_ids[idx], self.rows[idx])

    def to_array(self) -> np.ndarray:
        out = np.empty(self.shape, np.uint8)
        for i in range(len(self)):
            out[i] = self[i]
        return out

    def __array__(self, dtype=None, copy=None):
        arr = self.to_array()
        return arr if dtype is None else arr.astype(dtype)

    def __getstate__(self):  # DataLoader workers (spawn) reopen the maps instead of copying frames
        state = dict(self.__dict__)
        state["_maps"] = None
        return state


class FrameCache:
    """The disk cache of one preprocessing spec under `root` (see the module docstring)."""

    def __init__(self, root: str | Path, spec: PreprocessSpec, verify: str = "full",
                 shard_frames: int = DEFAULT_SHARD_FRAMES):
        if verify not in VERIFY_MODES:
            raise ValueError(f"verify must be one of {VERIFY_MODES}, got {verify!r}")
        self.root = Path(root).expanduser()
        self.spec = spec
        self.verify = verify
        self.shard_frames = max(1, int(shard_frames))
        self.key = spec_key(spec)
        self.dir = self.root / self.key
        self.hw = spec.input_hw
        self.frame_bytes = self.hw[0] * self.hw[1] * 3
        self.stats = {"hashed": 0, "decoded": 0, "failed": 0, "unreadable": 0, "from_cache": 0,
                      "shards_written": 0, "shards_rejected": 0}
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CacheError(f"cannot create the frame cache folder {self.dir}: {exc}") from None
        if not os.access(self.dir, os.W_OK):
            raise CacheError(f"the frame cache folder {self.dir} is not writable")

    # ------------------------------------------------------------------ locking
    @contextlib.contextmanager
    def _locked(self):
        with open(self.dir / ".lock", "a+") as f:
            if fcntl is not None:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                if fcntl is not None:
                    fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    # ------------------------------------------------------------------ hashing
    def _hashes(self, paths: list[Path], progress: bool) -> list[str | None]:
        """sha1 of every file (None: unreadable), from the database where size and mtime match."""
        stats: list[tuple[str, int, int] | None] = []
        for p in paths:
            try:
                st = os.stat(p)
                stats.append((str(Path(p).resolve()), st.st_size, st.st_mtime_ns))
            except OSError:
                stats.append(None)
        db = _HashDB(self.root / "filehashes.sqlite")
        try:
            known = db.lookup([s for s in stats if s is not None])
            it = iter(known)
            hashes: list[str | None] = [next(it) if s is not None else None for s in stats]
            todo = [i for i, (s, h) in enumerate(zip(stats, hashes)) if s is not None and h is None]
            new: list[tuple[str, int, int, str]] = []
            for i in tqdm(todo, desc="hashing frames", unit="img", disable=not progress or not todo):
                try:
                    hashes[i] = file_sha1(_read_bytes(paths[i]))
                except OSError as exc:
                    log.warning("cannot read %s: %s", paths[i], exc)
                    continue
                new.append((*stats[i], hashes[i]))
                if len(new) >= 10000:
                    db.store(new)
                    new = []
            db.store(new)
            self.stats["hashed"] += len(todo)
        finally:
            db.close()
        for i, s in enumerate(stats):
            if s is None:
                log.warning("cannot read %s: no such file", paths[i])
        return hashes

    # ------------------------------------------------------------------ shards
    def _shard_indexes(self) -> list[Path]:
        return sorted(self.dir.glob("shard-*.json"))

    def _check_shard(self, index_path: Path) -> dict | str:
        """The shard's index dict, or the reason it cannot be used (full checks once per process)."""
        data = index_path.with_suffix(".u8")
        try:
            ist, dst = index_path.stat(), data.stat()
            memo_key = (str(index_path), ist.st_ino, ist.st_mtime_ns, dst.st_ino, dst.st_size, dst.st_mtime_ns,
                        self.verify)
        except OSError:
            memo_key = None
        if memo_key is not None and memo_key in _VERIFIED:
            return _VERIFIED[memo_key]
        meta = self._check_shard_files(index_path, data)
        if memo_key is not None and not isinstance(meta, str):
            _VERIFIED[memo_key] = meta
        return meta

    def _check_shard_files(self, index_path: Path, data: Path) -> dict | str:
        try:
            meta = json.loads(index_path.read_text())
        except (OSError, ValueError) as exc:
            return f"unreadable index ({exc})"
        if not isinstance(meta, dict) or meta.get("format") != CACHE_FORMAT or meta.get("spec_key") != self.key:
            return "index of another format or spec"
        hashes, failed = meta.get("hashes"), meta.get("failed", {})
        if not isinstance(hashes, list) or not isinstance(failed, dict) or \
                meta.get("shape") != [len(hashes), self.hw[0], self.hw[1], 3]:
            return "index does not match its shape"
        try:
            size = data.stat().st_size
        except OSError:
            return "data file missing"
        if size != len(hashes) * self.frame_bytes:
            return f"data file has {size} bytes, expected {len(hashes) * self.frame_bytes}"
        if self.verify == "full" and _crc32_file(data) != meta.get("crc32"):
            return "CRC-32 of the data does not match"
        return meta

    def _remove_shard(self, index_path: Path) -> None:
        for p in (index_path, index_path.with_suffix(".u8")):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()

    def _clean_leftovers(self) -> None:
        """Under the lock: every write happens under it, so temporary files and data without an index are debris."""
        for p in self.dir.iterdir():
            if p.name.startswith(".tmp-") or (p.suffix == ".u8" and not p.with_suffix(".json").exists()):
                log.warning("frame cache: removing leftover %s (an interrupted write)", p.name)
                with contextlib.suppress(OSError):
                    p.unlink()

    def _scan(self) -> tuple[list[tuple[Path, dict]], dict[str, tuple[int, int]], dict[str, str]]:
        """Usable shards, hash -> (shard number, row), hash -> decode failure reason."""
        shards: list[tuple[Path, dict]] = []
        where: dict[str, tuple[int, int]] = {}
        failed: dict[str, str] = {}
        for index_path in self._shard_indexes():
            meta = self._check_shard(index_path)
            if isinstance(meta, str):
                log.warning("frame cache: shard %s rejected (%s); its frames will be decoded again",
                            index_path.stem, meta)
                self.stats["shards_rejected"] += 1
                self._remove_shard(index_path)
                continue
            sid = len(shards)
            shards.append((index_path.with_suffix(".u8"), meta))
            for row, h in enumerate(meta["hashes"]):
                where.setdefault(h, (sid, row))
            failed.update(meta["failed"])
        return shards, where, failed

    def _write_shard(self, hashes: list[str], frames: list[np.ndarray], failed: dict[str, str]) -> None:
        name = "shard-" + hashlib.sha1(("\n".join(hashes) + "|" + "\n".join(sorted(failed))).encode()).hexdigest()[:20]
        data_path, index_path = self.dir / f"{name}.u8", self.dir / f"{name}.json"
        tmp = self.dir / f".tmp-{os.getpid()}-{uuid.uuid4().hex}.u8"
        crc = 0
        try:
            with open(tmp, "wb") as f:
                for fr in frames:
                    b = np.ascontiguousarray(fr, np.uint8).tobytes()
                    crc = zlib.crc32(b, crc)
                    f.write(b)
                f.flush()
                os.fsync(f.fileno())
            meta = {"format": CACHE_FORMAT, "spec_key": self.key, "shape": [len(hashes), self.hw[0], self.hw[1], 3],
                    "dtype": "uint8", "crc32": crc, "hashes": hashes, "failed": failed}
            os.replace(tmp, data_path)
            _write_atomic(index_path, json.dumps(meta).encode())   # the commit point
            fsync_dir(self.dir)
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        self.stats["shards_written"] += 1

    def _decode_chunk(self, todo: list[tuple[str, Path]], bar) -> tuple[list[str], list[np.ndarray], dict[str, str]]:
        """Decode outside the lock: (hashes, frames, failures) of one claimed chunk."""
        hashes: list[str] = []
        frames: list[np.ndarray] = []
        failed: dict[str, str] = {}
        for h, path in todo:
            try:
                frame = preprocess.crop_resize(preprocess.decode_jpeg(_read_bytes(path)), self.spec)
            except ImageDecodeError as exc:
                log.warning("skipping %s: %s", path, exc)
                failed[h] = str(exc)
                self.stats["failed"] += 1
            except OSError as exc:       # vanished since it was hashed: not remembered
                log.warning("skipping %s: %s", path, exc)
            else:
                hashes.append(h)
                frames.append(frame)
                self.stats["decoded"] += 1
            bar.update(1)
        return hashes, frames, failed

    # ------------------------------------------------------------------ claims
    def _live_claims(self) -> set[str]:
        """Under the lock: hashes other processes are decoding now; claims of dead processes are removed."""
        claimed: set[str] = set()
        host = socket.gethostname()
        for p in self.dir.glob("claim-*.json"):
            try:
                c = json.loads(p.read_text())
                fresh = time.time() - float(c["created"]) < CLAIM_STALE_S
                alive = fresh and (_pid_alive(int(c["pid"])) if c.get("host") == host else True)
            except (OSError, ValueError, KeyError, TypeError):
                alive = False
            if not alive:
                log.warning("frame cache: removing the claim %s of a process that is gone", p.name)
                with contextlib.suppress(OSError):
                    p.unlink()
                continue
            claimed.update(c.get("hashes", []))
        return claimed

    def _claim(self, hashes: list[str]) -> Path:
        path = self.dir / f"claim-{os.getpid()}-{uuid.uuid4().hex[:12]}.json"
        _write_atomic(path, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                        "created": time.time(), "hashes": hashes}).encode())
        return path

    # ------------------------------------------------------------------ public
    def load(self, paths, progress: bool = False) -> tuple[FrameStore, np.ndarray]:
        """Frames of `paths` (in order) and an ok mask; decodes only what the cache lacks.

        Missing frames are decoded in chunks of `shard_frames`: a process claims a chunk under
        the lock, decodes it without the lock, and commits it as one shard under the lock, so
        several processes (torchrun ranks) decode different chunks at the same time and a job
        that needs other frames is not held up.
        """
        paths = [Path(p) for p in paths]
        hashes = self._hashes(paths, progress)
        first: dict[str, Path] = {}
        for h, p in zip(hashes, paths):
            if h is not None and h not in first:
                first[h] = p
        decoded_here: set[str] = set()
        bar = None
        with self._locked():
            _write_atomic(self.dir / "spec.json", json.dumps(_spec_identity(self.spec), indent=1).encode())
            self._clean_leftovers()
        try:
            while True:
                with self._locked():
                    shards, where, failed = self._scan()
                    missing = [h for h in first if h not in where and h not in failed]
                    if not missing:
                        break
                    claimed = self._live_claims()
                    free = [h for h in missing if h not in claimed][:self.shard_frames]
                    claim = self._claim(free) if free else None
                if bar is None:
                    bar = tqdm(total=len(missing), desc="decoding frames", unit="img", disable=not progress)
                if claim is None:        # the rest is being decoded by another process: wait for it
                    time.sleep(CLAIM_POLL_S)
                    continue
                try:
                    done, frames, bad = self._decode_chunk([(h, first[h]) for h in free], bar)
                    with self._locked():
                        if done or bad:
                            self._write_shard(done, frames, bad)
                        decoded_here.update(done)
                        decoded_here.update(bad)
                        claim.unlink()
                finally:
                    with contextlib.suppress(FileNotFoundError):
                        claim.unlink()
                if len(done) + len(bad) < len(free):   # files vanished since hashing: do not loop on them
                    gone = set(free) - set(done) - set(bad)
                    first = {h: p for h, p in first.items() if h not in gone}
        finally:
            if bar is not None:
                bar.close()
        todo = decoded_here
        ok = np.array([h is not None and h in where for h in hashes], bool)
        self.stats["unreadable"] = sum(h is None for h in hashes)
        self.stats["from_cache"] = sum(1 for h, o in zip(hashes, ok) if o and h not in todo)
        sid = np.array([where[h][0] if o else 0 for h, o in zip(hashes, ok)], np.int32)
        row = np.array([where[h][1] if o else 0 for h, o in zip(hashes, ok)], np.int64)
        store = FrameStore([p for p, _ in shards], self.hw, [len(m["hashes"]) for _, m in shards], sid, row)
        log.info("frame cache %s: %d frames, %d decoded now, %d read from the cache, %d not decodable, "
                 "%d unreadable", self.dir, len(paths), self.stats["decoded"], self.stats["from_cache"],
                 int((~ok).sum()) - self.stats["unreadable"], self.stats["unreadable"])
        return store, ok
