"""data/udacity/ rebuilt from its public sources: `python -m models.data sources --udacity --script`
(git clone + checkout of the pinned commit, then `models.recordings.data subset`), on real fixture frames."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from models.recordings.data import UDACITY_SUBSETS, SubsetSource, main, subset_recording, udacity_script

REPO = Path(__file__).resolve().parents[1]
FIX = REPO / "tests" / "fixtures"


def _image_names(line: bytes) -> list[str]:
    return [f.strip().replace("\\", "/").rsplit("/", 1)[-1] for f in line.decode().split(",")[:3]]


def test_the_three_recordings_are_pinned():
    assert [s.name for s in UDACITY_SUBSETS] == ["lake_a", "jungle_a_1200", "lake_w_150"]
    assert [s.rows for s in UDACITY_SUBSETS] == [2027, 1200, 150]
    for s in UDACITY_SUBSETS:
        assert len(s.commit) == 40 and all(c in "0123456789abcdef" for c in s.commit), s
    script = udacity_script()
    for s in UDACITY_SUBSETS:
        assert f"git clone -q https://github.com/{s.repo} " in script and f"checkout -q {s.commit}" in script
        assert f" data/udacity/{s.name} --rows {s.start}:{s.stop}:{s.step} " in script


def test_subset_copies_csv_lines_and_images_exactly(tmp_path):
    src = FIX / "lake_w_10"           # Windows paths, ", " separators, exponents
    n = subset_recording(src, tmp_path / "out", 1, 9, 3)
    lines = (src / "driving_log.csv").read_bytes().splitlines(keepends=True)
    assert n == 3
    assert (tmp_path / "out" / "driving_log.csv").read_bytes() == b"".join(lines[1:9:3])
    copied = sorted(p.name for p in (tmp_path / "out" / "IMG").iterdir())
    assert copied == sorted(name for ln in lines[1:9:3] for name in _image_names(ln))
    for name in copied:
        assert (tmp_path / "out" / "IMG" / name).read_bytes() == (src / "IMG" / name).read_bytes()


def test_subset_refuses_what_it_cannot_copy_exactly(tmp_path, capsys):
    with pytest.raises(ValueError, match="expected 11"):
        subset_recording(FIX / "lake_w_10", tmp_path / "a", 0, 10, 1, expect_source_rows=11)
    broken = tmp_path / "broken"
    shutil.copytree(FIX / "lake_w_10", broken)
    first = _image_names((broken / "driving_log.csv").read_bytes().splitlines()[0])[1]
    (broken / "IMG" / first).unlink()
    with pytest.raises(ValueError, match="missing"):
        subset_recording(broken, tmp_path / "b", 0, 10, 2)
    assert not (tmp_path / "b" / "driving_log.csv").exists()
    assert main(["subset", str(FIX / "lake_w_10"), str(tmp_path / "c"), "--rows", "5:2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--rows" in err


def test_the_script_rebuilds_from_a_git_clone_at_the_pinned_commit(tmp_path):
    """The generated script, run by bash: clone, checkout of the pinned commit (a later commit
    changes the CSV), subset; the result equals the rows of the pinned commit byte for byte."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    origin = tmp_path / "origin" / "someone" / "recording"
    shutil.copytree(FIX / "lake_a_40", origin)
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(origin)]
    subprocess.run(["git", "init", "-q", str(origin)], check=True)
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "recording"], check=True)
    pinned = subprocess.run([*git, "rev-parse", "HEAD"], check=True, capture_output=True, text=True).stdout.strip()
    pinned_csv = (origin / "driving_log.csv").read_bytes()
    (origin / "driving_log.csv").write_bytes(pinned_csv.splitlines(keepends=True)[0])   # a later commit
    subprocess.run([*git, "commit", "-q", "-am", "later"], check=True)
    sub = SubsetSource("lake_small", "someone/recording", pinned, ".", 0, 40, 2, 40, "lake")
    work = tmp_path / "work"
    work.mkdir()
    script = udacity_script(subsets=(sub,), url_base=f"{tmp_path / 'origin'}/")
    (work / "get.sh").write_text(script)
    res = subprocess.run(["bash", "get.sh"], cwd=work, capture_output=True, text=True, timeout=120,
                         env={"PATH": "/usr/bin:/bin", "PYTHON": sys.executable, "PYTHONPATH": str(REPO),
                              "HOME": str(tmp_path)})
    assert res.returncode == 0, res.stderr
    out = work / "data" / "udacity" / "lake_small"
    lines = pinned_csv.splitlines(keepends=True)
    assert (out / "driving_log.csv").read_bytes() == b"".join(lines[0:40:2])
    names = [n for ln in lines[0:40:2] for n in _image_names(ln)]
    assert sorted(p.name for p in (out / "IMG").iterdir()) == sorted(names)
    assert all((out / "IMG" / n).read_bytes() == (FIX / "lake_a_40" / "IMG" / n).read_bytes() for n in names)
