import numpy as np

from fieldnav.bench.walks import run_walk


def test_short_seamless_walk_end_to_end(demo_site, demo_map):
    """Street → doorway → indoor loops → plaza: the ESKF stays close, never inside a forbidden building."""
    from fieldnav.engine.settings import PipelineSettings

    r = run_walk("seamless", 7, demo_site, make=PipelineSettings(estimators=["eskf"]).build_estimators,
                 ablation=False, offline=False)
    eskf = r.errors["eskf"]
    assert len(eskf) > 1000
    assert np.sqrt(np.mean(eskf**2)) < np.sqrt(np.mean(r.errors["gnss_raw"] ** 2))
    assert np.sqrt(np.mean(eskf**2)) < np.sqrt(np.mean(r.errors["pdr_only"] ** 2))
    assert r.inside_forbidden["eskf"] == 0
    assert np.all(np.isfinite(r.trajectories["eskf"]))
