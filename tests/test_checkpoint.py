"""Checkpoint files: data only, written so they can always be read back."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from models.core.checkpoint import CheckpointError, load_checkpoint, read_checkpoint_dict, save_checkpoint
from models.core.registry import create_model, get_preprocess


def test_provenance_with_non_plain_values_still_loads_with_weights_only(tmp_path):
    # torch.__version__ is a str subclass: stored as-is, weights_only=True would refuse the file.
    provenance = {"torch": torch.__version__, "data": [Path("/rec/a")], "loss": np.float32(0.25),
                  "shape": (66, 200)}
    path = save_checkpoint(tmp_path / "m.pt", create_model("laksnet"), "laksnet", {},
                           get_preprocess("laksnet"), provenance)
    loaded = load_checkpoint(path)
    assert loaded.provenance == {"torch": str(torch.__version__), "data": ["/rec/a"], "loss": 0.25,
                                 "shape": [66, 200]}
    assert type(loaded.provenance["torch"]) is str


def test_objects_are_refused_at_save_time_not_at_load_time(tmp_path):
    with pytest.raises(TypeError, match="provenance.bad"):
        save_checkpoint(tmp_path / "m.pt", create_model("laksnet"), "laksnet", {},
                        get_preprocess("laksnet"), {"bad": object()})
    assert not (tmp_path / "m.pt").exists()


@pytest.mark.parametrize("content", [b"", b"abcd", b"not a zip archive at all" * 10])
def test_junk_files_get_one_clear_error(tmp_path, content):
    path = tmp_path / "junk.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        read_checkpoint_dict(path)


def test_a_plain_state_dict_is_not_taken_for_a_checkpoint(tmp_path):
    path = tmp_path / "sd.pt"
    torch.save(create_model("laksnet").state_dict(), path)
    with pytest.raises(CheckpointError, match="is not a laksnet-drive-checkpoint"):
        load_checkpoint(path)
