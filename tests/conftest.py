from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
REALDATA = ROOT.parent / "shared" / "realdata"


@pytest.fixture(autouse=True)
def _own_runtime_dir(tmp_path_factory, monkeypatch):
    """Every test talks to engines in a runtime directory of its own, never the user's (a test's
    `record` once attached to, or left behind, the engine of whoever ran the suite); one it left
    running is stopped."""
    from fieldnav.engine.server import EngineClient, engine_alive

    rt = tmp_path_factory.mktemp("rt")
    monkeypatch.setenv("FIELDNAV_RUNTIME_DIR", str(rt))
    yield
    if engine_alive(rt / "engine.sock"):
        EngineClient(rt / "engine.sock").request({"cmd": "shutdown"})


@pytest.fixture(scope="session")
def realdata() -> Path:
    """The shared real-device captures; tests using it skip when the folder is absent."""
    if not REALDATA.is_dir():
        pytest.skip("../shared/realdata is not present")
    return REALDATA


@pytest.fixture(scope="session")
def demo_site():
    from fieldnav.core.site import DEMO_SITE, load_site

    return load_site(DEMO_SITE)


@pytest.fixture(scope="session")
def demo_map(demo_site):
    from fieldnav.core.mapconstraint import MapConstraint

    return MapConstraint(demo_site)
