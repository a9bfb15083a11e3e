"""The disk-backed decode-once frame cache (models.training.cache), on real recorded frames in a tmp dir."""
from __future__ import annotations

import json
import multiprocessing
import pickle
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from models.training import cache as cache_mod
from models.core import preprocess
from models.training.augment import AugmentConfig
from models.training.cache import FrameCache, FrameStore, spec_key
from models.training.dataset import SteeringDataset, build_cache, make_samples
from models.core.laksnet import LAKSNET_PREPROCESS
from models.core.nvidia import NVIDIA_PREPROCESS
from models.recordings.drivelog import read_recording

FIX = Path(__file__).parent / "fixtures"


@pytest.fixture
def rec_dir(tmp_path) -> Path:
    dst = tmp_path / "lake"
    shutil.copytree(FIX / "lake_a_40", dst)
    return dst


@pytest.fixture
def counters(monkeypatch):
    """Count JPEG decodes (the project's one decoder) and JPEG file reads made by the cache."""
    n = {"decode": 0, "read": 0}
    real_decode, real_read = preprocess.decode_jpeg, cache_mod._read_bytes

    def decode(data):
        n["decode"] += 1
        return real_decode(data)

    def read(path):
        n["read"] += 1
        return real_read(path)

    monkeypatch.setattr(preprocess, "decode_jpeg", decode)
    monkeypatch.setattr(cache_mod, "_read_bytes", read)
    return n


def _paths(rec_dir: Path, rows: int = 10) -> list[Path]:
    return [s.path for s in make_samples(read_recording(rec_dir).rows[:rows], 0.2)]


def test_second_run_reads_and_decodes_no_jpeg(rec_dir, tmp_path, counters):
    paths = _paths(rec_dir)
    root = tmp_path / "cache"
    store, ok = FrameCache(root, LAKSNET_PREPROCESS).load(paths)
    assert ok.all() and len(store) == 30 and counters["decode"] == 30
    first = store.to_array()
    counters.update(decode=0, read=0)
    store2, ok2 = FrameCache(root, LAKSNET_PREPROCESS).load(paths)      # "the second run"
    assert counters == {"decode": 0, "read": 0}
    assert ok2.all() and np.array_equal(store2.to_array(), first)
    # epochs read the memory-mapped frames, never a JPEG
    ds = SteeringDataset(make_samples(read_recording(rec_dir).rows[:10], 0.2), LAKSNET_PREPROCESS,
                         AugmentConfig(), cache_dir=root)
    for epoch in (1, 2):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            ds[i]
    assert counters == {"decode": 0, "read": 0}


def test_same_arrays_and_samples_as_the_in_memory_cache(rec_dir, tmp_path):
    samples = make_samples(read_recording(rec_dir).rows[:8], 0.2)
    cfg = AugmentConfig()
    mem = SteeringDataset(samples, LAKSNET_PREPROCESS, cfg, seed=3, cache=True)
    disk = SteeringDataset(samples, LAKSNET_PREPROCESS, cfg, seed=3, cache_dir=tmp_path / "c")
    assert disk.images.shape == mem.images.shape == (24, 66, 200, 3) and disk.images.dtype == np.uint8
    assert np.array_equal(np.asarray(disk.images), mem.images)
    for ds in (mem, disk):
        ds.set_epoch(2)
    for i in range(len(samples)):
        (a, sa), (b, sb) = mem[i], disk[i]
        assert np.array_equal(a.numpy(), b.numpy()) and sa == sb
    # NVIDIA's input (another spec) gets its own folder, and the same frames as decoding directly
    nv, ok = FrameCache(tmp_path / "c", NVIDIA_PREPROCESS).load([s.path for s in samples])
    ref, ok_ref = build_cache([s.path for s in samples], NVIDIA_PREPROCESS)
    assert ok.all() and ok_ref.all() and np.array_equal(nv.to_array(), ref)
    assert spec_key(NVIDIA_PREPROCESS) != spec_key(LAKSNET_PREPROCESS)
    assert sorted(p.name for p in (tmp_path / "c").iterdir() if p.is_dir()) == sorted(
        [spec_key(NVIDIA_PREPROCESS), spec_key(LAKSNET_PREPROCESS)])


def _shard(root: Path) -> tuple[Path, Path]:
    (index,) = sorted((root / spec_key(LAKSNET_PREPROCESS)).glob("shard-*.json"))
    return index, index.with_suffix(".u8")


@pytest.mark.parametrize("damage", ["flip a byte", "truncate", "index without data", "bad index json"])
def test_damaged_cache_is_detected_and_rebuilt(rec_dir, tmp_path, counters, damage):
    paths = _paths(rec_dir, 5)
    root = tmp_path / "cache"
    store, _ = FrameCache(root, LAKSNET_PREPROCESS).load(paths)
    want = store.to_array()
    index, data = _shard(root)
    if damage == "flip a byte":
        raw = bytearray(data.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        data.write_bytes(bytes(raw))
    elif damage == "truncate":
        with open(data, "r+b") as f:
            f.truncate(data.stat().st_size - 100)
    elif damage == "index without data":
        data.unlink()
    else:
        index.write_text(index.read_text()[:50])
    counters.update(decode=0)
    cache = FrameCache(root, LAKSNET_PREPROCESS)
    store2, ok = cache.load(paths)
    assert cache.stats["shards_rejected"] == 1 and counters["decode"] == 15
    assert ok.all() and np.array_equal(store2.to_array(), want)
    counters.update(decode=0)
    FrameCache(root, LAKSNET_PREPROCESS).load(paths)
    assert counters["decode"] == 0


def test_half_written_leftovers_are_removed_and_never_used(rec_dir, tmp_path, counters):
    paths = _paths(rec_dir, 4)
    root = tmp_path / "cache"
    d = root / spec_key(LAKSNET_PREPROCESS)
    d.mkdir(parents=True)
    # what a crash mid-write leaves: a temporary file, and data whose index was never renamed in
    (d / ".tmp-999-abc.u8").write_bytes(b"\0" * 1000)
    (d / "shard-0123456789abcdef0123.u8").write_bytes(b"\0" * 39600 * 12)
    store, ok = FrameCache(root, LAKSNET_PREPROCESS).load(paths)
    assert ok.all() and counters["decode"] == 12
    assert np.array_equal(store.to_array(), build_cache(paths, LAKSNET_PREPROCESS)[0])
    names = sorted(p.name for p in d.iterdir())
    assert not any(n.startswith(".tmp-") for n in names) and "shard-0123456789abcdef0123.u8" not in names
    assert all((d / n).with_suffix(".json").exists() for n in names if n.endswith(".u8"))


def test_a_crash_while_writing_leaves_no_usable_half_shard(rec_dir, tmp_path, monkeypatch, counters):
    paths = _paths(rec_dir, 4)
    root = tmp_path / "cache"
    real = cache_mod._write_atomic

    def crash(path, data):
        if path.suffix == ".json" and path.name.startswith("shard-"):
            raise KeyboardInterrupt("killed")
        return real(path, data)

    monkeypatch.setattr(cache_mod, "_write_atomic", crash)
    with pytest.raises(KeyboardInterrupt):
        FrameCache(root, LAKSNET_PREPROCESS).load(paths)
    monkeypatch.setattr(cache_mod, "_write_atomic", real)
    counters.update(decode=0)
    store, ok = FrameCache(root, LAKSNET_PREPROCESS).load(paths)
    assert ok.all() and counters["decode"] == 12
    assert np.array_equal(store.to_array(), build_cache(paths, LAKSNET_PREPROCESS)[0])


def test_shards_duplicates_and_bad_images(rec_dir, tmp_path, counters):
    paths = _paths(rec_dir, 6)
    dup = rec_dir / "IMG" / "copy_of_first.jpg"          # the same frame under another name
    shutil.copy(paths[0], dup)
    bad = rec_dir / "IMG" / "broken.jpg"
    bad.write_bytes(b"not a jpeg at all")
    missing = rec_dir / "IMG" / "missing.jpg"
    root = tmp_path / "cache"
    cache = FrameCache(root, LAKSNET_PREPROCESS, shard_frames=5)
    store, ok = cache.load(paths + [dup, bad, missing])
    assert ok.tolist() == [True] * 19 + [False, False]
    assert counters["decode"] == 19                       # 18 frames + the broken one; the copy is not decoded
    assert cache.stats["shards_written"] == 4             # 5 + 5 + 5 + 3 frames (the last one also notes the failure)
    assert np.array_equal(store[18], store[0])
    counters.update(decode=0)
    store2, ok2 = FrameCache(root, LAKSNET_PREPROCESS).load(paths + [dup, bad, missing])
    assert counters["decode"] == 0 and ok2.tolist() == ok.tolist()   # the broken image is not tried again
    # a changed file is hashed again and decoded again
    shutil.copy(paths[1], paths[0])
    counters.update(decode=0, read=0)
    store3, _ = FrameCache(root, LAKSNET_PREPROCESS).load(paths[:1])
    assert counters["read"] == 1 and counters["decode"] == 0         # its new content is frame 1's: cached
    assert np.array_equal(store3[0], store[1])


def test_store_pickles_without_its_frames(rec_dir, tmp_path):
    store, _ = FrameCache(tmp_path / "c", LAKSNET_PREPROCESS).load(_paths(rec_dir, 10))
    store[0]
    blob = pickle.dumps(store)
    assert len(blob) < 10000 < store.nbytes
    again = pickle.loads(blob)
    assert isinstance(again, FrameStore) and np.array_equal(again[7], store[7])
    sub = store.take([3, 1])
    assert len(sub) == 2 and np.array_equal(sub[1], store[1])


def _load_in_child(args):
    root, paths, shard_frames = args
    cache = FrameCache(root, LAKSNET_PREPROCESS, shard_frames=shard_frames)
    store, ok = cache.load(paths)
    return cache.stats["decoded"], bool(ok.all()), store.to_array().sum(dtype=np.int64)


@pytest.mark.parametrize("shard_frames", [8192, 4])
def test_two_processes_at_once_decode_each_frame_once(rec_dir, tmp_path, shard_frames):
    paths = [str(p) for p in _paths(rec_dir, 40)]
    root = str(tmp_path / "cache")
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        results = pool.map(_load_in_child, [(root, paths, shard_frames)] * 2)
    # one chunk: one process decodes it, the other waits; small chunks: they may share the work,
    # but no frame is decoded twice and both get every frame
    assert sum(r[0] for r in results) == 120
    if shard_frames == 8192:
        assert sorted(r[0] for r in results) == [0, 120]
    assert all(r[1] for r in results) and results[0][2] == results[1][2]
    d = Path(root) / spec_key(LAKSNET_PREPROCESS)
    metas = [json.loads(p.read_text()) for p in d.glob("shard-*.json")]
    assert sum(len(m["hashes"]) for m in metas) == 120 and not list(d.glob("claim-*"))


def test_a_claim_left_by_a_dead_process_does_not_block(rec_dir, tmp_path, counters):
    paths = _paths(rec_dir, 4)
    root = tmp_path / "cache"
    cache = FrameCache(root, LAKSNET_PREPROCESS)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    hashes = [cache_mod.file_sha1(p.read_bytes()) for p in paths]
    (cache.dir / "claim-dead.json").write_text(json.dumps(
        {"pid": dead.pid, "host": socket.gethostname(), "created": time.time(), "hashes": hashes}))
    store, ok = cache.load(paths)
    assert ok.all() and counters["decode"] == 12 and not list(cache.dir.glob("claim-*"))


def test_training_with_a_disk_cache(tmp_path):
    import torch

    from models.core.checkpoint import load_checkpoint
    from models.training.train import TrainConfig, main, train

    torch.set_num_threads(1)
    out = train(TrainConfig(data=[str(FIX / "lake_a_40")], epochs=1, out=str(tmp_path / "m.pt"), progress=False,
                            plot=False, cache_dir=str(tmp_path / "cache")))
    assert load_checkpoint(out).provenance["train_samples"] > 0
    assert any((tmp_path / "cache" / spec_key(LAKSNET_PREPROCESS)).glob("shard-*.json"))
    rc = main(["--data", str(FIX / "jungle_a_20"), "--val-data", str(FIX / "lake_w_10"), "--epochs", "1",
               "--out", str(tmp_path / "m2.pt"), "--no-progress", "--threads", "1", "--cache-dir", "memory"])
    assert rc == 0
