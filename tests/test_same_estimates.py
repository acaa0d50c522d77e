"""Every estimate of every back-end is what tests/data/estimates_reference.json holds: an indoor,
an outdoor and a seamless walk, every 10th estimate, positions and covariances to 1e-9. It was
written before the code was re-laid into packages (issue 23) and guards refactors since; a change
meant to move estimates writes it again, in the same commit:
``python -m tests.test_same_estimates``."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Estimate
from fieldnav.engine.runner import simulated_inputs
from fieldnav.engine.settings import PipelineSettings

REFERENCE = Path(__file__).parent / "data" / "estimates_reference.json"
SCENARIOS = ("indoor", "outdoor", "seamless")
WALKS = "simulated_inputs(SCENARIO, 0, duration=60.0), PipelineSettings() defaults, every 10th estimate: " \
        "t, e, n, var_e, cov_en, var_n"


def _estimates(scenario: str) -> dict[str, list]:
    run, msgs = simulated_inputs(scenario, 0, duration=60.0)
    pipe = PipelineSettings().build(run.site, MapConstraint(run.site))
    got: dict[str, list] = {}
    for o in pipe.run(msgs):
        if isinstance(o, Estimate) and o.estimator in ("eskf", "fgo", "pf"):
            got.setdefault(o.estimator, []).append([o.t, o.e, o.n, *o.cov])
    return {name: rows[::10] for name, rows in got.items()}


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_estimates_are_the_reference(scenario):
    want = json.loads(REFERENCE.read_text())["estimates"][scenario]
    got = _estimates(scenario)
    for name, rows in want.items():
        ours = np.array(got[name])
        assert ours.shape == np.array(rows).shape, name
        assert np.allclose(ours, rows, rtol=0, atol=1e-9), (name, np.abs(ours - rows).max())


if __name__ == "__main__":
    out = {s: {k: [[round(x, 10) for x in row] for row in v] for k, v in _estimates(s).items()} for s in SCENARIOS}
    REFERENCE.write_text(json.dumps({"walks": WALKS, "estimates": out}, separators=(",", ":")))
    print(f"wrote {REFERENCE}", file=sys.stderr)
