"""`make typecheck` sees across our modules: an import of disastervc.common.X resolves to common/X.py, so a
wrong type from another module is an error, not an Any that passes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROBE = '''from disastervc.common.sim.params import SimParams

zeta: int = SimParams()
'''


@pytest.mark.slow
def test_a_type_error_across_modules_is_reported(tmp_path: Path) -> None:
    """The probe beside the whole package, with the Makefile's script and pyproject.toml's options; a cache
    of its own (about 25 s of CPU cold) so a concurrent `make typecheck` cannot disturb it."""
    probe = tmp_path / "cross_module_probe.py"
    probe.write_text(PROBE)
    result = subprocess.run(
        [sys.executable, "tools/typecheck.py", "--cache-dir", str(tmp_path / "mypy-cache"), str(probe)],
        cwd=ROOT, capture_output=True, text=True, timeout=240, check=False)
    assert result.returncode == 1, result.stdout + result.stderr
    assert (f'{probe}:3: error: Incompatible types in assignment (expression has type "SimParams", '
            'variable has type "int")') in result.stdout, result.stdout
    assert "import-not-found" not in result.stdout, result.stdout
