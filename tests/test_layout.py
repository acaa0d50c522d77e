"""The architecture holds: import-linter's contracts (.importlinter) pass, and fail when broken."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINT = Path(sys.executable).parent / "lint-imports"


def _lint(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(LINT), "--no-cache", "--config", str(root / ".importlinter")], cwd=root,
                          env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"}, capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def copy(tmp_path_factory) -> Path:
    if not LINT.exists():
        pytest.skip("import-linter is not installed (pip install -e '.[test]')")
    dst = tmp_path_factory.mktemp("layout")
    for name in ("fieldnav", "drivers", "screens"):
        shutil.copytree(ROOT / name, dst / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / ".importlinter", dst)
    return dst


def test_the_import_contracts_hold(copy):
    r = _lint(copy)
    assert r.returncode == 0 and "0 broken" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("module, line, contract", [
    ("fieldnav/core/frame.py", "from fieldnav.estimators import eskf", "is layered"),
    ("fieldnav/simulator/gnss.py", "from fieldnav.sensing import uwb", "shares no code"),
    ("fieldnav/engine/pipeline.py", "import screens.live", "wires devices and screens"),
])
def test_a_bad_import_breaks_its_contract(copy, module, line, contract):
    path = copy / module
    before = path.read_text()
    try:
        path.write_text(before + f"\n{line}  # noqa\n")
        r = _lint(copy)
    finally:
        path.write_text(before)
    assert r.returncode != 0, r.stdout
    broken = r.stdout[r.stdout.index("Broken contracts"):]
    assert contract in broken, r.stdout


def test_ruff_finds_nothing():
    """The lint rules of pyproject.toml ([tool.ruff]) hold over the code and the tests."""
    ruff = Path(sys.executable).parent / "ruff"
    if not ruff.exists():
        pytest.skip("ruff is not installed (pip install -e '.[test]')")
    r = subprocess.run([str(ruff), "check", "--no-cache", "fieldnav", "drivers", "screens", "tests"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:]
