"""The recording reader on real recordings and on the quirks real users' CSVs have."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from models.recordings.drivelog import (RecordingError, combine, frame_timestamp_s, image_file_name, read_recording,
                               read_recordings)

FIX = Path(__file__).parent / "fixtures"


def _copy_images(src: Path, dst: Path) -> list[str]:
    (dst / "IMG").mkdir(parents=True)
    names = sorted(p.name for p in (src / "IMG").iterdir())
    for n in names:
        shutil.copy(src / "IMG" / n, dst / "IMG" / n)
    return names


def _stamps(names: list[str]) -> list[str]:
    return sorted({n.split("_", 1)[1] for n in names if n.startswith("center_")})


def test_real_windows_recording_with_space_separators_and_exponents():
    rec = read_recording(FIX / "lake_w_10")
    assert rec.report.rows_ok == 10 and rec.report.data_lines == 10 and not rec.report.header
    first = rec.rows[0]
    assert first.center == FIX / "lake_w_10" / "IMG" / "center_2020_05_09_22_16_31_233.jpg"
    assert first.left.name == "left_2020_05_09_22_16_31_233.jpg" and first.right.is_file()
    assert (first.steering, first.throttle, first.brake) == (-1.0, 0.3632253, 0.0)
    assert first.speed_mph == pytest.approx(0.8321652)
    assert [r.row_index for r in rec.rows] == list(range(10))
    assert rec.name == "lake_w_10"


def test_real_recordings_with_paths_containing_spaces_and_plain_commas():
    jungle = read_recording(FIX / "jungle_a_20")
    lake = read_recording(FIX / "lake_a_40" / "driving_log.csv")   # the CSV path works too
    assert len(jungle) == 20 and len(lake) == 40
    assert all(r.center.is_file() and r.left.is_file() and r.right.is_file() for r in jungle.rows + lake.rows)
    assert lake.rows[2].steering == 0.15
    rows = combine([jungle, lake])
    assert len(rows) == 60 and rows[0].recording == "jungle_a_20" and rows[-1].recording == "lake_a_40"


def test_header_linux_paths_relative_paths_missing_images_and_decimal_commas(tmp_path):
    names = _copy_images(FIX / "lake_w_10", tmp_path)
    stamps = _stamps(names)
    (tmp_path / "IMG" / f"left_{stamps[3]}").unlink()          # one side image lost
    (tmp_path / "IMG" / f"center_{stamps[4]}").unlink()        # one center image lost
    lines = ["center,left,right,steering,throttle,brake,speed"]
    for i, s in enumerate(stamps):
        if i % 3 == 0:
            paths = [f"/home/bob/sim data/IMG/{c}_{s}" for c in ("center", "left", "right")]
        elif i % 3 == 1:
            paths = [f"IMG/{c}_{s}" for c in ("center", "left", "right")]
        else:
            paths = [f"D:\\rec\\IMG\\{c}_{s}" for c in ("center", "left", "right")]
        nums = ["-2.5E-02", "0.5", "0", "9.75"]
        if i == 6:
            nums = ["-0,025", "0,5", "0", "9,75"]              # a German-locale row
        lines.append(", ".join(paths + nums))
    lines.insert(3, "")                                        # blank line
    lines.append("garbage line without images")
    (tmp_path / "driving_log.csv").write_bytes(("\ufeff" + "\r\n".join(lines) + "\r\n").encode("utf-8"))

    rec = read_recording(tmp_path)
    rep = rec.report
    assert rep.header is True
    assert rep.data_lines == 11
    assert rep.missing_center == [4]
    assert rep.missing_side == {"left": 1, "right": 0}
    assert len(rep.decimal_comma_rows) == 1
    assert len(rep.malformed_rows) == 1
    assert rep.rows_ok == 8 and len(rec.rows) == 8 and rep.rows_skipped == 3
    assert all(r.steering == -0.025 and r.speed_mph == 9.75 for r in rec.rows)
    assert next(r for r in rec.rows if r.row_index == 3).left is None
    assert all(r.center.parent == tmp_path / "IMG" for r in rec.rows)
    text = rep.summary()
    assert "8/11 rows usable" in text and "decimal-comma" in text and "center image" in text


def test_a_whole_decimal_comma_recording_is_reported_and_refused_for_training(tmp_path):
    names = _copy_images(FIX / "lake_w_10", tmp_path)
    lines = [", ".join([f"C:\\x\\IMG\\{c}_{s}" for c in ("center", "left", "right")] + ["0,1", "1", "0", "30,2"])
             for s in _stamps(names)]
    (tmp_path / "driving_log.csv").write_text("\n".join(lines))
    rec = read_recording(tmp_path)
    assert rec.rows == [] and len(rec.report.decimal_comma_rows) == 10
    with pytest.raises(RecordingError, match="decimal-comma"):
        read_recordings([tmp_path])


def test_missing_folder_and_missing_csv_are_clear_errors(tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        read_recording(tmp_path / "nope")
    with pytest.raises(RecordingError, match="driving_log.csv"):
        read_recording(tmp_path)


def test_name_helpers():
    assert image_file_name(r"C:\Users\A B\IMG\center_2018_07_16_17_11_43_382.jpg ") == "center_2018_07_16_17_11_43_382.jpg"
    assert image_file_name("/home/x/IMG/left_1.jpg") == "left_1.jpg"
    assert frame_timestamp_s("center_2018_07_16_17_11_43_382.jpg") == pytest.approx(17 * 3600 + 11 * 60 + 43.382)
    assert frame_timestamp_s("foo.jpg") is None
