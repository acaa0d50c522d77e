"""Running the pipeline into a recorder: live (devices, emulated or simulated) and in replay.

One loop for both: every input is written to the recording *before* it is pushed into the
pipeline, and every output right after, so the file holds the pipeline's inputs in the order it
took them. A replay reads them back in that order through a pipeline built from the recorded
settings, which is why it reproduces the recorded estimates exactly.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

from fieldnav.core.messages import Estimate, GroundTruth, RawBytes
from fieldnav.core.progress import walk_progress
from fieldnav.engine.pipeline import Pipeline
from fieldnav.io.recorder import Labels, Recorder, RecorderError
from fieldnav.io.sessions import Session
from fieldnav.simulator import SimRun, simulate, truth_messages


@dataclass
class RunResult:
    inputs: int
    outputs: int
    seconds: float  # of recorded time
    stop_reason: str | None
    estimates: dict[str, int] = field(default_factory=dict)  # per back-end

    def estimates_text(self) -> str:
        """How many estimates each back-end gave — or that none started, and what they start from."""
        if not any(self.estimates.values()):
            return "no estimates: no back-end started (they start from GNSS fixes or UWB ranges to the site's anchors)"
        return "estimates: " + ", ".join(f"{k} {v}" for k, v in self.estimates.items())


def run_into(messages: Iterable, pipe: Pipeline, rec: Recorder, stop: threading.Event | None = None,
             on_input: Callable[[object], None] | None = None) -> RunResult:
    """Push every message through ``pipe``, recording inputs and outputs; ends at the end of the
    messages, on ``stop``, or when the recorder stops (disk full)."""
    n_in = n_out = 0
    estimates: dict[str, int] = {}
    t_first = t_last = None
    try:
        for msg in messages:
            if (stop is not None and stop.is_set()) or not rec.active:
                break
            rec.write(msg)
            n_in += 1
            t_last = msg.t
            t_first = msg.t if t_first is None else t_first
            if on_input is not None:
                on_input(msg)
            if isinstance(msg, (GroundTruth, RawBytes)):  # recorded, not estimated from
                continue
            for out in pipe.push(msg):
                rec.write(out)
                n_out += 1
                if isinstance(out, Estimate):
                    estimates[out.estimator] = estimates.get(out.estimator, 0) + 1
        for out in pipe.flush():
            rec.write(out)
            n_out += 1
            if isinstance(out, Estimate):
                estimates[out.estimator] = estimates.get(out.estimator, 0) + 1
    except BaseException:
        rec.abandon()  # a half-made derived session is not kept (nor does it replace an old one)
        raise
    rec.close()  # the file gets its summary and footer (and replaces the old one, with --force)
    return RunResult(n_in, n_out, (t_last - t_first) if t_first is not None else 0.0, rec.stop_reason, estimates)


CALIBRATION_DISTANCE = 30.0  # m: the taped line an operator walks to calibrate K


def calibrated_k(seed: int, world=None, unit: str = "m/s2") -> float:
    """K as a field team gets it: the same walker walks a taped 30 m line in the same world and
    ``fieldnav calibrate``'s code turns the detected steps into K. Nothing from the walker's truth.
    Every scenario of a walker shares it, so the demo and random worlds' values are kept."""
    from fieldnav.core.site import DEMO_SITE, Site

    if isinstance(world, Site) and world.path == DEMO_SITE:
        world = None  # the demo world, however it is named
    if world is None or isinstance(world, int):
        return _calibrated_k(seed, world, unit)
    return _calibrated_k.__wrapped__(seed, world, unit)


@lru_cache(maxsize=64)
def _calibrated_k(seed: int, world, unit: str) -> float:
    from fieldnav.core.messages import ImuSample
    from fieldnav.sensing.calibration import amplitudes_from_imu, k_from_walk
    from fieldnav.sensing.pdr import PdrConfig

    run = simulate("line30", seed, world)
    imu = [m for m in run.messages() if isinstance(m, ImuSample)]
    return k_from_walk(CALIBRATION_DISTANCE, amplitudes_from_imu(imu, PdrConfig(k_unit=unit)), unit)


def simulated_inputs(scenario: str, seed: int, duration: float | None = None, world=None) -> tuple[SimRun, Iterator]:
    """A simulated walk's sensor messages with its ground truth merged in, in host-time order;
    ``duration`` (s) walks the scenario's loop until that long."""
    run = simulate(scenario, seed, world, distance=duration * 1.6 if duration else None)
    msgs = heapq.merge(run.messages(), truth_messages(run), key=lambda m: m.t)
    if duration:
        msgs = (m for m in msgs if m.t <= duration)
    return run, msgs


def paced(messages: Iterable, speed: float = 1.0, clock: Callable[[], float] = time.monotonic) -> Iterator:
    """Yield messages no faster than their time stamps (as devices deliver them)."""
    start, t0 = clock(), None
    for m in messages:
        t0 = m.t if t0 is None else t0
        delay = start + (m.t - t0) / speed - clock()
        if delay > 0:
            time.sleep(delay)
        yield m


def replay(session: Session, out: Path, estimators: list[str] | None = None,
           overrides: list[str] | None = None, name: str | None = None, overwrite: bool = False,
           quiet: bool = True, inputs: list | None = None) -> RunResult:
    """Re-run the pipeline on a session's recorded inputs (or ``inputs``: the same decoded
    again from its raw bytes) into a new session file (never the session itself; an existing
    one only with ``overwrite``)."""
    if out.exists() and out.resolve() == session.path.resolve():
        raise RecorderError(f"{out} is the session being replayed: give another output")
    from fieldnav.engine.settings import PipelineSettings

    settings = PipelineSettings.recorded(session).with_overrides(overrides or [])
    if estimators:
        settings = settings.with_overrides([f"estimators={','.join(estimators)}"])
    site = session.site()
    lab = session.labels
    notes = (lab.get("notes", "") + f"\nreplay of {session.path.name}" +
             (f" with {' '.join(overrides)}" if overrides else "")).strip()
    labels = Labels(name or f"{lab.get('name', session.path.stem)} (replay)", lab.get("scenario", "other"),
                    lab.get("operator", ""), notes, settings.pdr.k, settings.pdr.k_unit)
    inputs = list(session.inputs()) if inputs is None else inputs
    start = inputs[0].t if inputs else 0.0
    rec = Recorder(out, site, settings, labels, epoch_offset=session.epoch_offset, start_t=start, overwrite=overwrite)
    with walk_progress("replay", start, inputs[-1].t if inputs else start, quiet) as on_input:
        return run_into(inputs, settings.build(site), rec, on_input=on_input)
