"""The one-way layers of pyproject.toml's [tool.importlinter] contracts hold (import-linter)."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _lint_imports() -> Path:
    exe = Path(sys.executable).parent / "lint-imports"
    if not exe.exists():
        pytest.fail(f"lint-imports: not found next to {sys.executable}; install the test extras (pip install -e '.[test]')")
    return exe


def test_imports_follow_the_layers():
    proc = subprocess.run([str(_lint_imports()), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"lint-imports found a wrong-way import:\n{proc.stdout}\n{proc.stderr}"
    assert "0 broken" in proc.stdout and "2 kept" in proc.stdout, proc.stdout


def test_a_wrong_way_import_breaks_the_contract(tmp_path):
    """The contract is live: a copy of the layer config with the bottom above the method fails."""
    text = (ROOT / "pyproject.toml").read_text()
    start = text.index("[tool.importlinter]")
    cfg = text[start:].replace(
        '"compliance.control : compliance.identification : compliance.learning : compliance.evaluation",\n'
        '    "compliance.session | compliance.robot_model",',
        '"compliance.session | compliance.robot_model",\n'
        '    "compliance.control : compliance.identification : compliance.learning : compliance.evaluation",',
    )
    assert cfg != text[start:], "pyproject.toml: the layers list changed; update this test's swap"
    (tmp_path / ".importlinter.toml").write_text(cfg)
    proc = subprocess.run([str(_lint_imports()), "--no-cache", "--config", str(tmp_path / ".importlinter.toml")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "BROKEN" in proc.stdout, proc.stdout
