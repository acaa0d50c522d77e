"""One time-ordered engine: sensor messages → PDR → estimators → outputs.

The same object runs live (``push`` each message as it arrives) and offline (``run`` over an
iterable), so what an operator saw live is exactly what a replay recomputes.

Why a short reorder buffer: a step is only confirmed a few hundred milliseconds after its
heel strike, but a UWB or GNSS fix taken mid-step measures where the walker *is*. The pipeline
holds each absolute measurement until the step it falls in is known, then hands the
estimators the fraction of that step walked by the fix's time, the fix, and later the rest of
the step. Every back-end therefore sees positions at their own times (no half-step lag), for a
display latency of about one step. A fix taken while the walker stands is released once no
step can still claim it.
"""

from __future__ import annotations

import heapq
import math
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

from fieldnav.core.frame import LocalFrame
from fieldnav.core.messages import (
    Decision,
    Estimate,
    Gating,
    GnssFix,
    ImuSample,
    Motion,
    Step,
    UwbPosition,
    UwbRanges,
)
from fieldnav.estimators.base import EnuFix, Estimator
from fieldnav.sensing.pdr import PdrConfig, StepDetector

Output = Step | Estimate | Gating


@dataclass
class PipelineStats:
    imu: int = 0
    gnss: int = 0
    uwb: int = 0
    steps: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1


class Pipeline:
    """Feeds PDR and estimators in event-time order. Deterministic for a given message sequence."""

    def __init__(
        self,
        frame: LocalFrame,
        estimators: list[Estimator],
        pdr: PdrConfig | None = None,
        lag: float = 0.5,
        standing_gap: float = 1.2,
        timing: bool = False,
        start=None,
    ) -> None:
        self.frame = frame
        self.start = start  # a known start point (settings.StartPoint), applied once
        self.estimators = estimators
        self.pdr = StepDetector(pdr)
        self.lag = lag  # longest delay between a heel strike and its step's confirmation
        self.standing_gap = standing_gap  # no step within this of a fix: the walker is standing
        self.stats = PipelineStats()
        self.timing = timing
        self.update_ns: dict[str, list[int]] = {e.name: [] for e in estimators}
        self._fixes: list[tuple[float, int, object]] = []  # heap of (t, seq, measurement)
        self._seq = 0
        self._steps: deque[Step] = deque()
        self._frac_done = 0.0  # share of the next step already handed out
        self._last_step_t = -math.inf
        self._intervals: deque[float] = deque([0.53] * 3, maxlen=8)
        self._imu_t = -math.inf
        self._now = -math.inf
        self._last_t: dict[str, float] = {}

    # ------------------------------------------------------------------------ input
    def push(self, msg: object) -> list[Output]:
        """Take one sensor message; return whatever became final because of it."""
        out: list[Output] = []
        t = getattr(msg, "t", float("nan"))
        if not isinstance(t, (int, float)) or not math.isfinite(t):
            return self._refuse(out, msg, "non-finite timestamp")
        if self.start is not None and (self.start.t is None or t >= self.start.t):
            self._begin(t, out)
        if isinstance(msg, ImuSample):
            self.stats.imu += 1
            before = self.pdr.rejected
            step = self.pdr.push(msg)
            if self.pdr.rejected != before:
                return self._refuse(out, msg, "non-finite or out-of-order sample")
            self._imu_t = t
            if step is not None:
                self.stats.steps += 1
                self._steps.append(step)
                out.append(step)
        elif isinstance(msg, GnssFix):
            self.stats.gnss += 1
            if not self._in_order("gnss", t):
                return self._refuse(out, msg, "out-of-order timestamp")
            if not (math.isfinite(msg.lat) and math.isfinite(msg.lon) and abs(msg.lat) <= 90 and abs(msg.lon) <= 180):
                return self._refuse(out, msg, "non-finite or impossible lat/lon")
            if msg.fix_type < 2:
                return self._refuse(out, msg, "receiver reports no fix")
            h = msg.height if math.isfinite(msg.height) else None
            e, n, _ = self.frame.to_enu(msg.lat, msg.lon, h)
            self._queue(t, EnuFix(t, float(e), float(n), msg))
        elif isinstance(msg, UwbRanges):
            self.stats.uwb += 1
            if not self._in_order("uwb", t):
                return self._refuse(out, msg, "out-of-order timestamp")
            good = tuple(r for r in msg.ranges if math.isfinite(r.range) and r.range > 0)
            if not good:
                return self._refuse(out, msg, "no finite ranges")
            self._queue(t, msg if len(good) == len(msg.ranges) else UwbRanges(t, good, msg.t_device))
        elif isinstance(msg, UwbPosition):
            if not self._in_order("uwbpos:" + msg.source, t):
                return self._refuse(out, msg, "out-of-order timestamp")
            if not (math.isfinite(msg.e) and math.isfinite(msg.n)):
                return self._refuse(out, msg, "non-finite position")
            self._queue(t, msg)
        else:
            return self._refuse(out, msg, f"unknown message type {type(msg).__name__}")
        self._now = max(self._now, t)
        self._release(out, final=False)
        return out

    def flush(self) -> list[Output]:
        """Release everything still held (end of a recording)."""
        out: list[Output] = []
        self._release(out, final=True)
        for est in self.estimators:
            out.extend(est.finish())
        return out

    def run(self, messages: Iterable[object]) -> Iterator[Output]:
        """Offline: every output of a whole message stream, then the flush."""
        for m in messages:
            yield from self.push(m)
        yield from self.flush()

    def poll(self) -> list[Output]:
        """Outputs that became final without new input: none here (a
        :class:`~fieldnav.engine.parallel.ParallelPipeline`'s workers have some)."""
        return []

    def close(self) -> None:
        """Nothing to release (a ParallelPipeline stops its workers)."""

    def wait_ready(self, timeout: float = 60.0) -> bool:
        """Ready at once (a ParallelPipeline waits for its workers to build their back-ends)."""
        return True

    # ------------------------------------------------------------------------ internals
    def _begin(self, t: float, out: list[Output]) -> None:
        """Every back-end starts at the known point, at the first input from its time on
        (the first input at all without one)."""
        sp, self.start = self.start, None
        self._release(out, final=True)  # what came before the start is theirs to use first
        for est in self.estimators:
            out.extend(est.begin(t, sp.east, sp.north, sp.sd, f"started at {sp.describe()} (the operator's)"))
            self._emit(est, t, out)

    def _refuse(self, out: list[Output], msg: object, why: str) -> list[Output]:
        kind = type(msg).__name__
        self.stats.reject(f"{kind}: {why}")
        t = getattr(msg, "t", float("nan"))
        out.append(Gating(t if isinstance(t, float) else float("nan"), "pipeline", kind, Decision.REJECTED, why))
        return out

    def _in_order(self, key: str, t: float) -> bool:
        if t < self._last_t.get(key, -math.inf):
            return False
        self._last_t[key] = t
        return True

    def _queue(self, t: float, m: object) -> None:
        heapq.heappush(self._fixes, (t, self._seq, m))
        self._seq += 1

    def _watermark(self) -> float:
        """Time before which every step has been confirmed."""
        if self._imu_t > self._now - 1.0:
            return self._imu_t - self.lag
        return self._now - self.lag  # IMU silent (unplugged?): don't hold fixes forever

    def _release(self, out: list[Output], final: bool) -> None:
        wm = math.inf if final else self._watermark()
        while True:
            fix_t = self._fixes[0][0] if self._fixes else math.inf
            if self._steps and self._steps[0].t <= fix_t:
                self._apply_step(self._steps.popleft(), out)
                continue
            if not self._fixes:
                return
            nxt = self._steps[0] if self._steps else None
            if nxt is None and wm < fix_t + self.standing_gap:
                return  # its step may still be confirmed
            t, _, m = heapq.heappop(self._fixes)
            if nxt is not None:
                self._partial(nxt, t, out)
            self._dispatch(m, out)

    def _step_start(self, step: Step) -> float:
        period = sorted(self._intervals)[len(self._intervals) // 2]
        return max(self._last_step_t, step.t - 1.25 * period)

    def _partial(self, step: Step, t: float, out: list[Output]) -> None:
        start = self._step_start(step)
        frac = min(max((t - start) / max(step.t - start, 1e-3), 0.0), 1.0)
        if frac > self._frac_done + 1e-9:
            m = Motion(t, step.length, step.psi, frac - self._frac_done, step.index, step_end=False)
            self._frac_done = frac
            for est in self.estimators:
                self._call(est, est.motion, m, out)

    def _apply_step(self, step: Step, out: list[Output]) -> None:
        if math.isfinite(self._last_step_t) and step.t - self._last_step_t < 2.0:
            self._intervals.append(step.t - self._last_step_t)
        m = Motion(step.t, step.length, step.psi, 1.0 - self._frac_done, step.index, step_end=True)
        self._frac_done = 0.0
        self._last_step_t = step.t
        for est in self.estimators:
            self._call(est, est.motion, m, out)
            self._emit(est, step.t, out)

    def _dispatch(self, m: object, out: list[Output]) -> None:
        for est in self.estimators:
            if isinstance(m, EnuFix):
                self._call(est, est.gnss, m, out)
            elif isinstance(m, UwbRanges):
                self._call(est, est.uwb_ranges, m, out)
            elif not self._call(est, est.uwb_position, m, out):
                continue  # a back-end that fuses the ranges ignores the position solved from them
            self._emit(est, m.t, out)

    def _call(self, est: Estimator, fn, arg, out: list[Output]) -> list[Output]:
        if self.timing:
            t0 = time.perf_counter_ns()
            res = fn(arg)
            self.update_ns[est.name].append(time.perf_counter_ns() - t0)
        else:
            res = fn(arg)
        if res:
            out.extend(res)
        return res

    def _emit(self, est: Estimator, t: float, out: list[Output]) -> None:
        e = est.estimate(t)
        if e is not None and e.t == t:
            out.append(e)
