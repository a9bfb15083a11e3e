"""The shape of the imports: the drive server's wire path loads no torch, and the lazy model
registry's table of modules agrees with what the modules register."""
from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

from models import registry

WIRE_PATH = ("drive_server.protocol", "drive_server.stats", "drive_server.controller", "models.vehicle")


@pytest.mark.parametrize("module", WIRE_PATH)
def test_wire_path_imports_no_torch_and_no_cv2(module):
    # A fresh interpreter: this test process has torch loaded already.
    code = (f"import sys, {module}; heavy = [m for m in ('torch', 'cv2', 'onnxruntime') if m in sys.modules]; "
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"importing {module} loaded {out.stdout.strip()}"


def test_every_registered_name_is_in_the_module_table():
    registered_by: dict[str, str] = {}
    for module, names in registry.ARCH_MODULES.items():
        before = set(registry._REGISTRY)
        importlib.import_module(module)
        added = set(registry._REGISTRY) - before
        for name in names:
            assert name in registry._REGISTRY, f"{module} does not register {name}"
            registered_by[name] = module
        # a name registered by this module but missing from its row would never be found lazily
        assert added <= set(names), f"{module} registers {sorted(added - set(names))} not listed in ARCH_MODULES"
    assert set(registered_by) == set(registry.list_models())


def test_a_model_is_found_without_importing_the_package_first():
    code = ("import sys; from models import create_model; m = create_model('laksnet'); "
            "print('models.backbones' in sys.modules, sum(p.numel() for p in m.parameters()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "274017"]    # only LaksNet's module was imported


def test_an_unknown_model_name_lists_the_known_ones():
    with pytest.raises(KeyError, match="laksnet"):
        registry.create_model("no_such_net")
