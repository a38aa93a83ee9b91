"""CI dataset diff: the golden slice of the pipeline regenerates identically (within tolerance)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT


def test_golden_dataset_regenerates(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "golden.py"), "check", "--report",
                           str(tmp_path / "report.md")], capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "DIFFERENT" not in proc.stdout and "same" in proc.stdout
    assert "### Dataset diff" in (tmp_path / "report.md").read_text()
