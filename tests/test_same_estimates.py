"""Every estimate of every back-end is what it was before the code was re-laid into packages
(tests/data/estimates_before_layout.json, written by that code): an indoor, an outdoor and a
seamless walk, every 10th estimate, positions and covariances to 1e-9."""

import json
from pathlib import Path

import numpy as np
import pytest

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Estimate
from fieldnav.engine.runner import simulated_inputs
from fieldnav.engine.settings import PipelineSettings

BEFORE = Path(__file__).parent / "data" / "estimates_before_layout.json"


@pytest.mark.parametrize("scenario", ["indoor", "outdoor", "seamless"])
def test_estimates_are_those_before_the_relayout(scenario):
    want = json.loads(BEFORE.read_text())["estimates"][scenario]
    run, msgs = simulated_inputs(scenario, 0, duration=60.0)
    pipe = PipelineSettings().build(run.site, MapConstraint(run.site))
    got: dict[str, list] = {}
    for o in pipe.run(msgs):
        if isinstance(o, Estimate) and o.estimator in want:
            got.setdefault(o.estimator, []).append([o.t, o.e, o.n, *o.cov])
    for name, rows in want.items():
        ours = np.array(got[name][::10])
        assert ours.shape == np.array(rows).shape, name
        assert np.allclose(ours, rows, rtol=0, atol=1e-9), (name, np.abs(ours - rows).max())
