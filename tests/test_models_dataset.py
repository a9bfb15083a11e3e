"""Split by time, camera samples, the decode-once cache and the augmentations, on real frames."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.training.augment import AugmentConfig, augment, brightness, flip, shadow, shift
from models.training.dataset import SteeringDataset, load_model_image, make_samples, split_by_time
from models.core.laksnet import LAKSNET_PREPROCESS
from models.recordings.drivelog import read_recording

FIX = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def lake():
    return read_recording(FIX / "lake_a_40")


def test_split_by_time_gives_contiguous_blocks_with_guards(lake):
    rows = lake.rows * 10                                        # 400 rows in "time" order
    rows = [r.__class__(**{**r.__dict__, "row_index": i}) for i, r in enumerate(rows)]
    train, val = split_by_time(rows, val_fraction=0.2, block_rows=50, guard_rows=5)
    ti = {r.row_index for r in train}
    vi = sorted(r.row_index for r in val)
    assert not ti & set(vi)
    assert vi == list(range(100, 150)) + list(range(350, 400))   # blocks 2 and 7 of 8
    assert all(abs(t - v) > 5 for t in ti for v in vi)          # guard rows dropped
    assert len(train) == 400 - 100 - 10 - 5
    assert split_by_time(rows, 0.0) == (rows, [])
    with pytest.raises(ValueError):
        split_by_time(rows, 1.0)


def test_side_cameras_get_the_correction_with_the_right_sign(lake):
    row = lake.rows[2]                                           # steering 0.15
    s = make_samples([row], steering_correction=0.25)
    assert [(x.camera, round(x.steering, 6)) for x in s] == [("center", 0.15), ("left", 0.4), ("right", -0.1)]
    assert s[1].path == row.left and s[2].path == row.right
    assert len(make_samples(lake.rows, 0.2, side_cameras=False)) == 40
    zero = sum(r.steering == 0 for r in lake.rows)
    kept = make_samples(lake.rows, 0.0, side_cameras=False, keep_zero_fraction=0.0)
    assert len(kept) == 40 - zero and all(x.steering != 0 for x in kept)


def test_cache_gives_exactly_what_per_sample_decoding_gives(lake):
    samples = make_samples(lake.rows[:6], 0.2)
    cfg = AugmentConfig()
    cached = SteeringDataset(samples, LAKSNET_PREPROCESS, cfg, seed=3, cache=True)
    fresh = SteeringDataset(samples, LAKSNET_PREPROCESS, cfg, seed=3, cache=False)
    assert cached.images.shape == (18, 66, 200, 3) and cached.images.dtype == np.uint8
    for ds in (cached, fresh):
        ds.set_epoch(2)
    for i in range(len(samples)):
        (a, sa), (b, sb) = cached[i], fresh[i]
        assert a.dtype.is_floating_point is False and np.array_equal(a.numpy(), b.numpy()) and sa == sb
    cached.set_epoch(3)
    assert not np.array_equal(cached[0][0].numpy(), fresh[0][0].numpy())   # new epoch, new augmentation
    plain = SteeringDataset(samples, LAKSNET_PREPROCESS, None, cache=True)
    assert np.array_equal(plain[1][0].numpy(), load_model_image(samples[1].path, LAKSNET_PREPROCESS))
    assert plain[1][1].item() == pytest.approx(samples[1].steering)


def test_flip_mirrors_and_negates():
    img = load_model_image(FIX / "lake_a_40" / "IMG" / "center_2018_07_16_17_12_41_422.jpg", LAKSNET_PREPROCESS)
    out, s = flip(img, 0.3)
    assert s == -0.3 and np.array_equal(out[:, ::-1], img)


def test_shift_moves_the_image_and_steers_toward_the_road_center():
    img = np.zeros((66, 200, 3), np.uint8)
    img[:, 100:110] = 255
    moved = shift(img, 20)
    assert moved[:, 120:130].min() == 255 and moved[:, 100:110].max() == 0
    cfg = AugmentConfig(flip_prob=0, rotation_deg=0, shift_px=30, steering_per_shift_px=0.004, brightness=0,
                        shadow_prob=0)
    for seed in range(5):
        out, s = augment(img, 0.0, cfg, np.random.default_rng(seed), frame_to_model_x=200 / 320)
        # the bright bar moved by dx*200/320 px; steering moved by dx*0.004 (right shift -> steer right)
        dx_model = np.argmax(out[33, :, 0] > 128) - 100
        assert s == pytest.approx(dx_model / (200 / 320) * 0.004, abs=0.004)


def test_brightness_and_shadow_only_darken_or_brighten_luma():
    img = np.full((66, 200, 3), 100, np.uint8)
    assert brightness(img, 0.5).max() == 50 and brightness(img, 3.0).max() == 255
    yuv = np.full((66, 200, 3), 100, np.uint8)
    b = brightness(yuv, 0.5, "yuv")
    assert b[..., 0].max() == 50 and b[..., 1:].min() == 100
    sh = shadow(img, np.random.default_rng(0))
    assert sh.min() < 100 and sh.max() == 100 and (sh < 100).mean() < 1.0


def test_augment_keeps_steering_in_range():
    img = np.full((66, 200, 3), 100, np.uint8)
    cfg = AugmentConfig(shift_px=100, steering_per_shift_px=0.01)
    for seed in range(20):
        _, s = augment(img, 0.95, cfg, np.random.default_rng(seed))
        assert -1.0 <= s <= 1.0


def test_label_smoothing_replaces_steering_by_its_moving_average(lake):
    from models.training.dataset import smooth_rows
    rows = lake.rows[:10]
    sm = smooth_rows(rows, 3)
    s = [r.steering for r in rows]
    assert [r.center for r in sm] == [r.center for r in rows]
    assert sm[4].steering == pytest.approx((s[3] + s[4] + s[5]) / 3)
    assert sm[0].steering == pytest.approx((s[0] + s[1]) / 2)
    assert smooth_rows(rows, 1) == rows


def test_an_undecodable_image_is_skipped_with_a_warning(lake, tmp_path, caplog):
    import shutil
    bad = tmp_path / "center_broken.jpg"
    shutil.copy(lake.rows[0].center, bad)
    bad.write_bytes(bad.read_bytes()[:50])                     # a truncated JPEG
    samples = make_samples(lake.rows[:3], side_cameras=False)
    samples.insert(1, samples[0].__class__(bad, 0.5, "center", "x", 99))
    ds = SteeringDataset(samples, LAKSNET_PREPROCESS, None, cache=True)
    assert len(ds) == 3 and [s.path for s in ds.samples] == [s.path for s in samples if s.path != bad]
    assert "center_broken.jpg" in caplog.text
