"""The typed stub (`anyd.pyi`, installed as anyd/__init__.pyi) against the compiled module, by
mypy's stubtest: every class, method, property and argument of the one is in the other."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import anyd

# maturin's layout: the package's __init__.py re-exports the compiled submodule `anyd.anyd`, which
# has no stub of its own (the stub describes the package).
ALLOWLIST = "anyd.anyd\n"


def stubtest(package_dir: Path, cwd: Path) -> subprocess.CompletedProcess:
    (cwd / "allowlist.txt").write_text(ALLOWLIST)
    return subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "anyd", "--allowlist", "allowlist.txt", "--mypy-config-file", "none.ini"],
        cwd=cwd, env={**os.environ, "PYTHONPATH": str(package_dir)}, capture_output=True, text=True, timeout=600,
    )


def test_the_stub_matches_the_module(tmp_path):
    installed = Path(anyd.__file__).parent
    (tmp_path / "none.ini").write_text("[mypy]\n")
    proc = stubtest(installed.parent, tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Success: no issues found in 2 modules" in proc.stdout, proc.stdout


def test_stubtest_notices_a_stub_that_drifted(tmp_path):
    # A copy of the installed package whose stub lacks Lookups.city_level and lookup_many's out:
    # the check above is only worth something if this fails.
    package = tmp_path / "site" / "anyd"
    shutil.copytree(Path(anyd.__file__).parent, package)
    stub = package / "__init__.pyi"
    text = stub.read_text()
    drifted = text.replace("        out: _LookupsOut | None = None,\n", "")
    drifted = drifted.replace("    def city_level(self) -> npt.NDArray[np.bool_]:", "    def city_level_(self) -> npt.NDArray[np.bool_]:")
    assert drifted.count("city_level_") == 1 and "out: _LookupsOut" not in drifted
    stub.write_text(drifted)
    (tmp_path / "none.ini").write_text("[mypy]\n")
    proc = stubtest(tmp_path / "site", tmp_path)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert 'anyd.RegionMap.lookup_many is inconsistent, stub does not have parameter "out"' in proc.stdout
    assert "anyd.Lookups.city_level is not present in stub" in proc.stdout
