"""Leave-recordings-out validation: k-fold by recording (models.training.train --fold I/K)."""
from __future__ import annotations

from pathlib import Path

import torch

from models.training.augment import AugmentConfig
from models.core.checkpoint import load_checkpoint
from models.training.train import TrainConfig, main, train

FIX = Path(__file__).parent / "fixtures"
RECS = [str(FIX / "lake_a_40"), str(FIX / "jungle_a_20"), str(FIX / "lake_w_10")]


def test_a_fold_validates_on_whole_recordings_never_trained_on(tmp_path):
    torch.set_num_threads(1)
    out = train(TrainConfig(data=RECS, fold="1/3", arch="laksnet", epochs=1, batch_size=16, out=str(tmp_path / "f.pt"),
                            augment=AugmentConfig.none(), progress=False, plot=False))
    p = load_checkpoint(out).provenance
    assert p["split"]["method"] == "k-fold by recording, fold 1/3"
    assert [Path(d["path"]).name for d in p["split"]["val_data"]] == ["jungle_a_20"]
    assert [Path(d["path"]).name for d in p["data"]] == ["lake_a_40", "lake_w_10"]
    assert p["val_frames"] == 20                        # the whole recording, center camera


def test_a_bad_fold_is_one_clear_error(tmp_path, capsys):
    assert main(["--data", *RECS, "--fold", "3/3", "--out", str(tmp_path / "x.pt"), "--no-progress"]) == 2
    assert main(["--data", *RECS[:2], "--fold", "0/3", "--out", str(tmp_path / "x.pt"), "--no-progress"]) == 2
