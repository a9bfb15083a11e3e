"""What a run ran on: the interpreter, the libraries whose arithmetic reaches the weights and the
CPU, recorded in every trained checkpoint's provenance (`environment`).

Two runs of one command on one machine and install give the same weights bit for bit; on another
CPU or another build of OpenCV or torch they need not (docs/models.md, "Reruns"). torch picks its
CPU kernels by the instruction set it finds (`cpu_capability`: DEFAULT, AVX2, AVX512, ...), and
OpenCV's blur, JPEG codec and warps do the same, so these are what a rerun that differs is
compared by first.
"""
from __future__ import annotations

import platform
from importlib import metadata
from pathlib import Path

# the distributions whose versions are recorded: those that compute a sample or a weight
PACKAGES = ("torch", "torchvision", "numpy", "opencv-python-headless", "pillow")


def cpu_model(cpuinfo: str | Path = "/proc/cpuinfo") -> str:
    """The CPU's model name (Linux's /proc/cpuinfo; elsewhere platform.processor(), or 'unknown')."""
    try:
        for line in Path(cpuinfo).read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def package_versions(names: tuple[str, ...] = PACKAGES) -> dict[str, str | None]:
    """Installed version of each distribution (None: not installed)."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def run_environment() -> dict:
    """The interpreter, OS, CPU model, torch's CPU kernel level and the packages' versions."""
    import torch

    return {"python": platform.python_version(), "platform": platform.platform(),
            "machine": platform.machine(), "cpu_model": cpu_model(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "packages": package_versions()}
