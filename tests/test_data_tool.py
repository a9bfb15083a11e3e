"""python -m models.data: check, summarize, find duplicates, write a strict-JSON manifest (real fixture rows)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from models.recordings.data import (HELDOUT_DRIVERS, PUBLIC_SOURCES, SOURCES_BY_NAME, describe, find_duplicates, main,
                         manifest_paths, rebuild_script)
from models.recordings.drivelog import read_recording

FIX = Path(__file__).parent / "fixtures"


def _strict(text: str):
    def refuse(c):
        raise ValueError(f"not strict JSON: {c}")
    return json.loads(text, parse_constant=refuse)


def _renamed_copy(src: Path, dst: Path, prefix: str) -> Path:
    """The same frames (same bytes) under other file names, the CSV rewritten to match."""
    (dst / "IMG").mkdir(parents=True)
    lines = []
    for line in (src / "driving_log.csv").read_text().splitlines():
        fields = line.split(",")
        for i in range(3):
            name = fields[i].strip().replace("\\", "/").rsplit("/", 1)[-1]
            shutil.copy(src / "IMG" / name, dst / "IMG" / (prefix + name))
            fields[i] = "IMG/" + prefix + name
        lines.append(",".join(fields))
    (dst / "driving_log.csv").write_text("\n".join(lines) + "\n")
    return dst


def test_public_sources_and_the_split():
    assert sorted({s.number for s in PUBLIC_SOURCES}) == list(range(1, 17))
    assert len(PUBLIC_SOURCES) == 18                       # #7 is three folders
    held = sorted({s.number for s in PUBLIC_SOURCES if s.role == "heldout"})
    assert held == [1, 4, 7, 12, 15, 16]
    assert set(HELDOUT_DRIVERS) == {"davista123", "Alexeyyy", "0xR4Y", "b-sh", "Amrita248"}
    train_drivers = {s.driver for s in PUBLIC_SOURCES if s.role == "train"}
    assert not train_drivers & set(HELDOUT_DRIVERS)         # leave drivers out: no driver on both sides
    assert all(len(s.commit) == 40 for s in PUBLIC_SOURCES)
    script = rebuild_script()
    for s in PUBLIC_SOURCES:
        assert f"https://github.com/{s.repo} " in script and s.commit in script and f"data/public/{s.name}" in script
    assert SOURCES_BY_NAME["07-b-sh-track1_recover"].folder == "track1_recover"
    assert SOURCES_BY_NAME["04-Alexeyyy-sdr-training-data"].folder == "."


def test_summary_numbers_on_real_rows():
    (info,) = describe([FIX / "lake_a_40"], decode="all", track="lake", jobs=1)
    s = info.summary
    rows = read_recording(FIX / "lake_a_40").rows
    assert s["csv_rows"] == 40 and s["usable_rows"] == 40 and s["usable_rows_exact"]
    assert s["decode_check"] == {**s["decode_check"], "images_checked": 120, "failures": 0}
    assert s["steering"]["zero_share"] == round(sum(r.steering == 0 for r in rows) / 40, 4) == 0.65
    assert sum(s["steering"]["histogram"]["counts"]) == 40
    assert s["speed_mph"]["p50"] == pytest.approx(30.19, abs=0.01)
    assert info.track == "lake" and info.role == "train" and info.driver == "unknown"
    (sampled,) = describe([FIX / "lake_a_40"], decode="5", jobs=1)
    assert sampled.summary["decode_check"]["images_checked"] == 15 and not sampled.summary["usable_rows_exact"]


def test_an_undecodable_center_image_is_not_usable(tmp_path):
    rec = tmp_path / "rec"
    shutil.copytree(FIX / "lake_w_10", rec)
    first = read_recording(rec).rows[0].center
    first.write_bytes(first.read_bytes()[:300])            # a cut-off JPEG
    (info,) = describe([rec], decode="all", jobs=1)
    dc = info.summary["decode_check"]
    assert dc["failures"] == 1 and dc["failed_center_images"] == 1 and info.summary["usable_rows"] == 9
    assert main(["check", str(rec), "--decode", "all", "--jobs", "1"]) == 0


def test_duplicates_found_by_name_and_by_hash(tmp_path):
    a = tmp_path / "a"
    shutil.copytree(FIX / "lake_a_40", a)
    same = tmp_path / "same"                               # a plain copy: same names, same bytes
    shutil.copytree(FIX / "lake_a_40", same)
    renamed = _renamed_copy(FIX / "lake_w_10", tmp_path / "renamed", "x_")
    other = tmp_path / "w"
    shutil.copytree(FIX / "lake_w_10", other)
    infos = describe([a, same, renamed, other, FIX / "jungle_a_20"], decode="0", jobs=1)
    d = find_duplicates(infos)
    assert d["across"]["by_name"] == [{"a": "a", "b": "same", "frames": 40}]
    assert {"a": "a", "b": "same", "frames": 40} in d["across"]["by_hash"]
    assert {"a": "renamed", "b": "w", "frames": 10} in d["across"]["by_hash"]   # renamed: found by bytes only
    assert len(d["across"]["by_hash"]) == 2 and not d["split_leaks"]
    assert infos[0].summary["duplicates"] == {"within_by_name": 0, "within_by_hash": 0,
                                              "across_by_name": 40, "across_by_hash": 40}
    assert infos[4].summary["duplicates"]["across_by_hash"] == 0


def test_manifest_is_strict_json_and_refuses_a_leaking_split(tmp_path):
    pub = tmp_path / "public"
    train = pub / "05-GKPr0-Data"                          # named as the public table names it
    held = pub / "07-b-sh-track1_recover"
    shutil.copytree(FIX / "lake_a_40", train)
    shutil.copytree(FIX / "jungle_a_20", held)
    out = pub / "manifest.json"
    assert main(["manifest", str(train), str(held), "--out", str(out), "--decode", "all", "--jobs", "1"]) == 0
    m = _strict(out.read_text())
    by = {r["name"]: r for r in m["recordings"]}
    assert by["05-GKPr0-Data"]["driver"] == "GKPr0" and by["05-GKPr0-Data"]["role"] == "train"
    assert by["07-b-sh-track1_recover"]["role"] == "heldout" and by["07-b-sh-track1_recover"]["track"] == "lake"
    assert by["05-GKPr0-Data"]["rows"] == 40 and by["05-GKPr0-Data"]["path"] == "05-GKPr0-Data"
    assert by["05-GKPr0-Data"]["source"]["commit"] == "4b25a815f7d683ca7b2767e8788ac9a7010525c2"
    assert m["totals"]["train"]["rows"] == 40 and m["totals"]["heldout"]["rows"] == 20
    assert m["split"] == {"method": "leave-drivers-out", "heldout_drivers": ["b-sh"], "drivers_in_both_roles": [],
                          "duplicate_frames_across_roles": 0}
    assert manifest_paths(out, "train") == [pub / "05-GKPr0-Data"]
    assert manifest_paths(out, "heldout") == [pub / "07-b-sh-track1_recover"]
    # a recording not in the table takes its track and role from the flags
    extra = tmp_path / "mine"
    shutil.copytree(FIX / "lake_w_10", extra)
    out2 = tmp_path / "m2.json"
    assert main(["manifest", str(extra), "--out", str(out2), "--track", "lake", "--driver", "me",
                 "--role", "heldout", "--decode", "3", "--jobs", "1"]) == 0
    (r,) = _strict(out2.read_text())["recordings"]
    assert (r["driver"], r["track"], r["role"], r["source"]) == ("me", "lake", "heldout", None)
    # the same frames on both sides of the split: refused unless asked for
    leak = pub / "01-davista123-training_data"            # held out, but a copy of a training recording
    shutil.copytree(FIX / "lake_a_40", leak)
    out3 = tmp_path / "m3.json"
    assert main(["manifest", str(train), str(leak), "--out", str(out3), "--decode", "0", "--jobs", "1"]) == 1
    assert not out3.exists()
    assert main(["manifest", str(train), str(leak), "--out", str(out3), "--decode", "0", "--jobs", "1",
                 "--allow-split-leaks"]) == 0
    m3 = _strict(out3.read_text())
    assert m3["split"]["duplicate_frames_across_roles"] == 2                 # by name and by hash
    assert {x["kind"] for x in m3["duplicates"]["split_leaks"]} == {"by_name", "by_hash"}


def test_paths_and_errors_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["manifest", str(FIX / "lake_w_10"), "--out", str(out), "--decode", "0", "--jobs", "1"]) == 0
    capsys.readouterr()
    assert main(["paths", str(out), "--role", "train"]) == 0
    assert capsys.readouterr().out.strip() == str((FIX / "lake_w_10").resolve())
    assert main(["summary", str(tmp_path / "nope"), "--decode", "0"]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "laksnet-recordings-manifest/1", "recordings": [], "x": NaN}')
    assert main(["paths", str(bad)]) == 2
    assert main(["sources", "--script"]) == 0 and "git clone" in capsys.readouterr().out
