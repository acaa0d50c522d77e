from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
REALDATA = ROOT.parent / "shared" / "realdata"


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
