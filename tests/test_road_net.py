"""models.evaluation.road_net, the learned road reader: its labels follow the views exactly, it
trains end to end from a recording and its road.json, and models.road reads recordings with it."""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from models.core.preprocess import crop_resize, read_image
from models.evaluation import road, road_net
from models.evaluation.camera import UNITY_CAMERA, warp_model_image
from models.recordings.drivelog import read_recording

FIX = Path(__file__).parent / "fixtures"


def test_a_synthesized_view_and_a_mirror_carry_their_exact_pose():
    img = crop_resize(read_image(read_recording(FIX / "lake_w_10").rows[0].center), road_net.ROAD_NET_PREPROCESS)
    spec = road_net.ROAD_NET_PREPROCESS
    from models.training.augment import AugmentConfig
    only_view = road_net.PoseAugment(view_prob=1.0, flip_prob=0.0, photometric=AugmentConfig.none())
    rng = np.random.default_rng(3)
    out, off, hdg = road_net.augment_pose(img, 0.2, 0.01, only_view, rng, spec)
    rng = np.random.default_rng(3)
    rng.random()
    lat, yaw = rng.uniform(-1.5, 1.5), rng.uniform(-0.12, 0.12)
    assert off == pytest.approx(0.2 + lat) and hdg == pytest.approx(0.01 + yaw)
    assert np.array_equal(out, warp_model_image(img, spec, UNITY_CAMERA, lat, yaw))
    only_flip = road_net.PoseAugment(view_prob=0.0, flip_prob=1.0, photometric=AugmentConfig.none())
    out, off, hdg = road_net.augment_pose(img, 0.2, 0.01, only_flip, np.random.default_rng(0), spec)
    assert np.array_equal(out, img[:, ::-1])
    # a mirrored frame is seen by a camera yawed the other way: the car's heading flips about -yaw
    assert off == pytest.approx(-0.2) and hdg == pytest.approx(-0.01 - 2 * UNITY_CAMERA.yaw_rad)


def test_the_loss_fits_the_mean_robustly_and_the_sd_to_the_error():
    target = torch.tensor([[0.5, 0.02]])
    right = torch.tensor([[0.5, 0.02, -3.0, -3.0]])
    wrong = torch.tensor([[1.5, 0.02, -3.0, -3.0]])
    unsure = torch.tensor([[1.5, 0.02, 0.0, -3.0]])
    assert road_net.pose_loss(right, target) < road_net.pose_loss(wrong, target)
    assert road_net.pose_loss(unsure, target) < road_net.pose_loss(wrong, target)   # a wrong reading should say so
    # the sd's gradient does not move the mean
    out = wrong.clone().requires_grad_(True)
    road_net.pose_loss(out, target).backward()
    huber_only = wrong.clone().requires_grad_(True)
    torch.nn.functional.huber_loss(huber_only[:, :2] * torch.tensor([1.0, road_net.HEADING_SCALE]),
                                   target * torch.tensor([1.0, road_net.HEADING_SCALE]), delta=0.3).backward()
    assert torch.allclose(out.grad[:, :2], huber_only.grad[:, :2])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """RoadNet trained for two epochs on a real fixture recording and the line estimator's road.json."""
    tmp = tmp_path_factory.mktemp("road_net")
    rec = FIX / "lake_a_40"
    truth = tmp / "road.json"
    road.write_json(road.estimate_recording(rec), read_recording(rec).rows, truth)
    ckpt = tmp / "road_net.pt"
    env = {**__import__("os").environ, "LAKSNET_CACHE_DIR": str(tmp / "cache")}
    proc = subprocess.run([sys.executable, "-m", "models.road_net", "train", "--data", str(rec),
                           "--road-json", str(truth), "--out", str(ckpt), "--epochs", "2", "--rows-every", "1",
                           "--min-confidence", "0.5", "--batch-size", "8", "--threads", "1"],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr
    return ckpt, truth


def test_training_writes_a_checkpoint_that_models_road_reads_recordings_with(trained, tmp_path):
    ckpt, truth = trained
    net = road_net.load_road_net(ckpt)
    prov = net.provenance
    known_rows = sum(e["offset_m"] is not None and e["confidence"] >= 0.5 for e in json.loads(truth.read_text()))
    assert prov["epochs"] == 2 and prov["train_samples"] > known_rows     # centre plus side cameras
    assert len(prov["history"]) == 2 and prov["history"][1]["train"]["loss"] < prov["history"][0]["train"]["loss"] * 1.5
    out = tmp_path / "net.json"
    proc = subprocess.run([sys.executable, "-m", "models.road", str(FIX / "lake_w_10"), "--estimator", "net",
                           "--road-net", str(ckpt), "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    data = road.read_json(out)
    rows = read_recording(FIX / "lake_w_10").rows
    assert [d["image"] for d in data] == [r.center.name for r in rows]
    for d in data:
        assert set(d) == {"image", "offset_m", "heading_rad", "road_width_m", "confidence"}
        assert (d["offset_m"] is None) == (d["heading_rad"] is None)


def test_a_file_that_is_not_a_road_net_is_refused_in_one_line(tmp_path):
    bad = tmp_path / "x.pt"
    torch.save({"state_dict": {}}, bad)
    with pytest.raises(ValueError, match="not a RoadNet checkpoint"):
        road_net.load_road_net(bad)
    with pytest.raises(FileNotFoundError, match="python -m models.road_net train"):
        road_net.load_road_net(tmp_path / "missing.pt")
    proc = subprocess.run([sys.executable, "-m", "models.road", str(FIX / "lake_w_10"), "--estimator", "net",
                           "--road-net", str(bad), "--json", str(tmp_path / "o.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "not a RoadNet checkpoint" in proc.stderr and "Traceback" not in proc.stderr


class _RunsCodeWhenLoaded:
    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(os.environ["ROAD_NET_PWNED"]),))


def test_a_road_net_file_that_would_run_code_is_refused_and_nothing_runs(tmp_path, monkeypatch):
    """`--road-net FILE` is a user's path: loading it reads data only (weights_only), so a file whose
    unpickling would call a function is refused with one line and the function never runs."""
    marker = tmp_path / "ran"
    monkeypatch.setenv("ROAD_NET_PWNED", str(marker))
    bad = tmp_path / "evil.pt"
    torch.save({"kind": "road_net", "payload": _RunsCodeWhenLoaded()}, bad)
    with pytest.raises(ValueError, match="refused"):
        road_net.load_road_net(bad)
    assert not marker.exists()
    proc = subprocess.run([sys.executable, "-m", "models.road", str(FIX / "lake_w_10"), "--estimator", "net",
                           "--road-net", str(bad), "--json", str(tmp_path / "o.json")],
                          capture_output=True, text=True, timeout=120, env={**os.environ, "ROAD_NET_PWNED": str(marker)})
    assert proc.returncode == 2 and "refused" in proc.stderr and "Traceback" not in proc.stderr
    assert not marker.exists()


# --- the shipped RoadNet (checkpoints/road_net.pt, trained on centre frames of other recordings) ---

@pytest.fixture(scope="module")
def shipped():
    return road_net.load_road_net()


def test_the_shipped_net_reads_the_side_cameras_it_never_saw_at_their_known_offsets(shipped):
    """Trained on centre frames only (and none of these recordings): the left and right frames of
    the fixtures, each camera read and time-filtered on its own, differ from the centre by the
    cameras' known spacing (-0.806 / +0.825 m)."""
    assert shipped.provenance["side_cameras"] is False
    assert not {"lake_a", "lake_w_150"} & {Path(d).name for d in shipped.provenance["data"]}
    errs, left, right = [], [], []
    for rec in (FIX / "lake_a_40", FIX / "lake_w_10"):
        rows = read_recording(rec).rows
        est = {c: road.estimate_rows(rows, c, estimator="net", road_net=shipped) for c in ("center", "left", "right")}
        for i in range(len(rows)):
            for side, bucket in (("left", left), ("right", right)):
                if est["center"][i].known and est[side][i].known:
                    d = est[side][i].offset_m - est["center"][i].offset_m
                    bucket.append(d)
                    errs.append(abs(d - UNITY_CAMERA.camera_offset_m(side)))
    assert len(left) >= 20 and len(right) >= 20
    assert np.median(errs) < 0.15 and np.percentile(errs, 90) < 0.4
    assert -1.0 < np.median(left) < -0.6 and 0.6 < np.median(right) < 1.0


def test_the_shipped_net_reads_a_synthesized_view_at_its_offset(shipped):
    rows = read_recording(FIX / "lake_w_10").rows
    spec = road_net.ROAD_NET_PREPROCESS
    imgs = np.stack([crop_resize(read_image(r.center), spec) for r in rows])
    base = road_net.predict_model_images(shipped, imgs)
    for shift in (-0.8, 0.8):
        moved = road_net.predict_model_images(
            shipped, np.stack([warp_model_image(im, spec, UNITY_CAMERA, shift, 0.0) for im in imgs]))
        change = moved[:, 0] - base[:, 0]
        assert np.median(np.abs(change - shift)) < 0.2, (shift, change)


def test_the_shipped_net_is_unsure_of_a_frame_without_a_road(shipped):
    grey = np.full((160, 320, 3), 128, np.uint8)
    bridge_and_road = [read_image(r.center) for r in read_recording(FIX / "lake_w_10").rows]
    sd = road_net.predict_model_images(shipped, np.stack([crop_resize(f, road_net.ROAD_NET_PREPROCESS)
                                                          for f in [grey] + bridge_and_road]))[:, 2]
    assert sd[0] > 2 * np.median(sd[1:])


def test_the_mirrored_reader_averages_a_frame_with_its_mirror_image(shipped):
    """--road-mirror: each reading is the mean of the net's reading and the mirrored image's,
    mapped back (offset -> -offset, heading -> -heading - 2 x camera yaw); so the mirror image of a
    frame reads exactly the mirrored pose, and the sd is the two sds' root mean square."""
    mirrored = road_net.load_road_net(mirror=True)
    assert mirrored.provenance["mirror_read"] is True
    spec = road_net.ROAD_NET_PREPROCESS
    imgs = np.stack([crop_resize(read_image(r.center), spec) for r in read_recording(FIX / "lake_a_40").rows[:12]])
    flipped = np.ascontiguousarray(imgs[:, :, ::-1])
    a, b = road_net.predict_model_images(shipped, imgs), road_net.predict_model_images(shipped, flipped)
    m = road_net.predict_model_images(mirrored, imgs)
    yaw = UNITY_CAMERA.yaw_rad
    np.testing.assert_allclose(m[:, 0], (a[:, 0] - b[:, 0]) / 2, atol=1e-5)
    np.testing.assert_allclose(m[:, 1], (a[:, 1] + (-b[:, 1] - 2 * yaw)) / 2, atol=1e-5)
    np.testing.assert_allclose(m[:, 2], np.sqrt((a[:, 2] ** 2 + b[:, 2] ** 2) / 2), rtol=1e-4)
    np.testing.assert_allclose(m[:, 4], (a[:, 4] + b[:, 4]) / 2, atol=1e-4)
    mf = road_net.predict_model_images(mirrored, flipped)
    np.testing.assert_allclose(mf[:, 0], -m[:, 0], atol=1e-5)
    np.testing.assert_allclose(mf[:, 1], -m[:, 1] - 2 * yaw, atol=1e-5)
    assert np.abs(a[:, 0] - m[:, 0]).max() > 1e-3        # the mirror reading does change the reading


def test_models_road_reads_with_the_mirrored_net_and_the_side_cameras_still_agree(tmp_path):
    """python -m models.road --estimator net --road-mirror: a reading per row, and the fixtures'
    side cameras read at their known offsets as closely as the plain net reads them."""
    rec = FIX / "lake_a_40"
    errs = {}
    for mirror in (False, True):
        out = {}
        for cam in ("center", "left"):
            path = tmp_path / f"{cam}_{mirror}.json"
            cmd = [sys.executable, "-m", "models.road", str(rec), "--estimator", "net", "--camera", cam, "--json", str(path)]
            proc = subprocess.run(cmd + (["--road-mirror"] if mirror else []), capture_output=True, text=True, timeout=300)
            assert proc.returncode == 0, proc.stderr
            out[cam] = json.loads(path.read_text())
        assert len(out["center"]) == len(read_recording(rec).rows)
        errs[mirror] = [abs(lf["offset_m"] - c["offset_m"] - UNITY_CAMERA.camera_offset_m("left"))
                        for c, lf in zip(out["center"], out["left"]) if c["offset_m"] is not None and lf["offset_m"] is not None]
    assert len(errs[True]) >= 20
    assert np.median(errs[True]) < 0.15 and np.median(errs[True]) <= np.median(errs[False]) + 0.03
    # the line estimator has no mirror reading: said in one line, not ignored
    proc = subprocess.run([sys.executable, "-m", "models.road", str(rec), "--road-mirror", "--json", str(tmp_path / "x.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--road-mirror reads frames with RoadNet" in proc.stderr and "Traceback" not in proc.stderr


def test_the_rig_reader_reads_a_held_out_jungle_drivers_side_cameras_to_issue_15s_targets():
    """checkpoints/road_net_rig10.pt, read as docs/closedloop.md reads it (mirror, curves filter),
    on 40 consecutive rows of a jungle driver no RoadNet trained on or was chosen by
    (tests/fixtures/jungle_b_40: rows 400-439 of 15-b-sh-track2_new, each camera read and filtered on
    its own): the centre is known on at least half the rows and left - centre / right - centre read
    the prefab's -0.806 / +0.825 m to a median <= 0.10 m and a p90 <= 0.25 m."""
    net = road_net.load_road_net(road_net.DEFAULT_ROAD_NET.with_name("road_net_rig10.pt"), mirror=True)
    trained_on = {Path(d).name for d in net.net.provenance["data"]}
    assert "15-b-sh-track2_new" not in trained_on and net.net.provenance["rig_weight"] > 0
    rows = read_recording(FIX / "jungle_b_40").rows
    est = {c: road.estimate_rows(rows, c, estimator="net", road_net=net, road_filter=road.road_filter_named("curves"))
           for c in ("center", "left", "right")}
    errs = [abs(est[side][i].offset_m - est["center"][i].offset_m - UNITY_CAMERA.camera_offset_m(side))
            for i in range(len(rows)) for side in ("left", "right") if est["center"][i].known and est[side][i].known]
    assert np.mean([p.known for p in est["center"]]) >= 0.5 and len(errs) >= 40
    assert np.median(errs) <= 0.10 and np.percentile(errs, 90) <= 0.25, (np.median(errs), np.percentile(errs, 90))


def test_an_ensemble_reads_the_members_mean_and_is_unsure_where_they_disagree(shipped, tmp_path):
    """--road-net A B: the offset, heading and width are the members' mean; the sd is the deep
    ensemble's, sqrt(mean member variance + variance of the members' means), so two members that
    disagree make a reading less sure than either; one net twice reads as that net; a one-path list
    is the plain net; and python -m models.road reads a recording with two nets."""
    ckpts = [road_net.DEFAULT_ROAD_NET, road_net.DEFAULT_ROAD_NET.with_name("road_net_rig.pt")]
    ens = road_net.load_road_net(ckpts)
    rig = road_net.load_road_net(ckpts[1])
    assert isinstance(ens, road_net.EnsembleRoadNet) and len(ens.provenance["ensemble"]) == 2
    assert isinstance(road_net.load_road_net([ckpts[0]]), road_net.RoadNet)
    spec = road_net.ROAD_NET_PREPROCESS
    imgs = np.stack([crop_resize(read_image(r.center), spec) for r in read_recording(FIX / "lake_a_40").rows[:12]])
    a, b = road_net.predict_model_images(shipped, imgs), road_net.predict_model_images(rig, imgs)
    e = road_net.predict_model_images(ens, imgs)
    np.testing.assert_allclose(e[:, [0, 1, 4]], (a[:, [0, 1, 4]] + b[:, [0, 1, 4]]) / 2, atol=1e-5)
    spread = (a[:, 0] - b[:, 0]) / 2
    np.testing.assert_allclose(e[:, 2], np.sqrt((a[:, 2] ** 2 + b[:, 2] ** 2) / 2 + spread ** 2), rtol=1e-4)
    assert np.abs(spread).max() > 1e-3                      # the two nets do differ on these frames
    twice = road_net.predict_model_images(road_net.load_road_net([ckpts[0], ckpts[0]]), imgs)
    np.testing.assert_allclose(twice, a, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="at least two"):
        road_net.EnsembleRoadNet([shipped])
    out = tmp_path / "ens.json"
    proc = subprocess.run([sys.executable, "-m", "models.road", str(FIX / "lake_w_10"), "--estimator", "net",
                           "--road-net", *map(str, ckpts), "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(out.read_text())
    assert len(rows) == len(read_recording(FIX / "lake_w_10").rows) and any(r["offset_m"] is not None for r in rows)


def test_the_held_out_truth_cache_is_made_with_the_reader_and_filter_asked_for(tmp_path):
    """benchmarks/heldout_drivers.py's road truth (--road-estimator net --road-mirror --road-filter
    curves): the cached estimate is the mirror-read, curve-filtered one, not the default."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from heldout_drivers import road_truth
    from models.evaluation.road_filter import ROAD_FILTERS
    rec = str(FIX / "lake_a_40")
    plain, _ = road_truth(rec, tmp_path / "plain", None, {"estimator": "net", "road_net": road_net.load_road_net()})
    asked = {"estimator": "net", "road_net": road_net.load_road_net(mirror=True), "road_filter": ROAD_FILTERS["curves"]}
    both, seconds = road_truth(rec, tmp_path / "both", None, asked)
    assert seconds > 0 and (tmp_path / "both" / "lake_a_40.json").exists()
    rows = read_recording(rec).rows
    direct = road.estimate_rows(rows, estimator="net", road_net=asked["road_net"], road_filter=ROAD_FILTERS["curves"])
    assert len(both) == len(plain) == len(rows)
    for cached, p in zip(both, direct):
        assert (cached["offset_m"] is None) == (p.offset_m is None)
        if p.offset_m is not None:
            assert abs(cached["offset_m"] - p.offset_m) < 1e-3
    assert any(a["offset_m"] is not None and b["offset_m"] is not None and abs(a["offset_m"] - b["offset_m"]) > 0.01
               for a, b in zip(plain, both))

    # the options that made a cached estimate are kept beside it; another reader's are refused
    mirrored = {"estimator": "net", "road_net": None, "road_mirror": True, "road_filter": "curves"}
    first, seconds = road_truth(rec, tmp_path / "kept", None, asked, mirrored)
    assert seconds > 0 and json.loads((tmp_path / "kept" / "lake_a_40.estimator.json").read_text()) == mirrored
    again, seconds = road_truth(rec, tmp_path / "kept", None, asked, mirrored)
    assert seconds == 0.0 and again == first
    with pytest.raises(SystemExit, match="another --road-dir"):
        road_truth(rec, tmp_path / "kept", None, asked, {**mirrored, "road_mirror": False})


def test_balancing_repeats_the_smaller_tracks_samples():
    from types import SimpleNamespace
    lake = [SimpleNamespace(recording="03-rmunoz78-Track_1", row_index=i) for i in range(30)]
    jungle = [SimpleNamespace(recording="13-nicholas-necyk-track2", row_index=i) for i in range(10)]
    unknown = [SimpleNamespace(recording="13-nicholas-necyk-track2", row_index=99)]
    road_truth = {(s.recording, s.row_index): object() for s in lake + jungle}
    out = road_net.balanced_by_track(lake + jungle + unknown, road_truth)
    assert sum(s.recording.startswith("13") for s in out) == 30 and sum(s.recording.startswith("03") for s in out) == 30
    assert unknown[0] not in out
    assert road_net.balanced_by_track(lake, road_truth) == lake
