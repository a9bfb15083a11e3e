"""models.core.environment: the CPU model and package versions a checkpoint's provenance records."""
from __future__ import annotations

from models.core.environment import cpu_model, package_versions


def test_cpu_model_is_read_from_cpuinfo_and_has_a_fallback(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9654 96-Core Processor\n")
    assert cpu_model(info) == "AMD EPYC 9654 96-Core Processor"
    assert cpu_model(tmp_path / "missing")          # platform.processor() or "unknown", never an error


def test_a_package_that_is_not_installed_reads_none():
    versions = package_versions(("numpy", "no-such-distribution-xyz"))
    assert versions["numpy"] and versions["no-such-distribution-xyz"] is None
