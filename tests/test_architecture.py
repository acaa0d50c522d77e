import subprocess
import sys


def test_core_imports_no_textual_and_no_serial():
    code = (
        "import sys, fieldnav, fieldnav.engine.pipeline, fieldnav.bench.walks, fieldnav.simulator, fieldnav.cli.main;"
        "bad = [m for m in ('textual', 'serial') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
