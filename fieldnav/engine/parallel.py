"""The back-ends spread over the cores: the same pipeline, some estimators in worker processes.

Three back-ends in one Python process share one core, and the factor graph alone takes about
half of it. So :class:`ParallelPipeline` runs the costliest back-ends each in a worker process
of its own, and the rest here. Every worker runs an ordinary :class:`~fieldnav.engine.pipeline.Pipeline`
with its own step detector on the same messages: the steps are deterministic, so each back-end
computes exactly what it computes in one process (a replay still reproduces a recording); only
when its outputs arrive changes (a batch of messages later).

A worker is also a wall around gtsam, whose fixed-lag smoother can abort in C++ where no
``except`` reaches: the worker dies, not the engine and not the recording. Its back-ends are
restarted afresh (they start again from the next fixes) and the loss is reported as a rejected
``worker`` gating for each of them.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import multiprocessing as mp
import os
import threading
from collections import deque
from collections.abc import Iterable, Iterator

from fieldnav.core.messages import Decision, Gating
from fieldnav.engine.pipeline import Output, Pipeline

log = logging.getLogger(__name__)

COSTLIEST_FIRST = ("fgo", "pf", "eskf")  # measured alone on a 15-min walk: 4.7, 3.1 and 1.8 s
BATCH = 256  # messages per send (about 2 s of a walk); the engine also sends what waits at every pump
MAX_RESTARTS = 5  # per worker: a back-end that keeps dying on this walk's data is stopped for good
FLUSH_TIMEOUT = 600.0  # s to wait for a worker to finish its back-ends at the end of a run


def plan(names: list[str], cores: int | None = None) -> list[list[str]]:
    """Groups of estimators, the first for this process: each of the costliest gets a worker of
    its own while a core is left for it (this process keeps one), the rest stay here."""
    cores = cores if cores is not None else (os.cpu_count() or 1)
    ranked = sorted(names, key=lambda n: COSTLIEST_FIRST.index(n) if n in COSTLIEST_FIRST else len(COSTLIEST_FIRST))
    n_workers = max(0, min(cores - 1, len(names) - 1))
    apart = ranked[:n_workers]
    return [[n for n in names if n not in apart]] + [[n] for n in apart]


_FIELDS: dict[type, tuple[str, ...] | None] = {}


def _pack(items: Iterable[object]) -> list[tuple]:
    """Messages and outputs as (class, field values) for the pipe. Pickled one by one, the frozen
    dataclasses cost four times as much: an IMU sample 23 µs there and back, as a tuple 6 µs
    (a walk brings 100 a second to every worker)."""
    out = []
    for o in items:
        cls = type(o)
        names = _FIELDS.get(cls, ())
        if names == ():
            names = _FIELDS[cls] = tuple(f.name for f in dataclasses.fields(o)) if dataclasses.is_dataclass(o) else None
        out.append((cls, tuple(getattr(o, n) for n in names)) if names is not None else (None, o))
    return out


def _unpack(items: list[tuple]) -> list:
    return [cls(*vals) if cls is not None else vals for cls, vals in items]


def _serve(conn, spec: tuple) -> None:
    """A worker's loop: build the back-ends, push every batch, answer a flush; a ``build`` swaps
    in fresh back-ends (a new recording, new settings) without a new interpreter. Every answer
    carries the generation of the back-ends that gave it, so none of the old ones' outputs in
    flight are taken for the new ones'."""
    from fieldnav.engine.settings import (
        PipelineSettings,  # the worker builds its own (gtsam objects do not pickle)
    )

    def build(spec: tuple) -> Pipeline:
        settings, site, names, timing = spec
        return PipelineSettings.from_dict({**settings, "estimators": names}).build(site, timing=timing)

    gen, names = 0, spec[2]
    try:
        pipe = build(spec)
        conn.send(("ready", gen, []))
        while True:
            kind, payload = conn.recv()
            if kind == "push":
                out: list[Output] = []
                for m in _unpack(payload):
                    out += pipe.push(m)
                conn.send(("out", gen, _pack(_own(out, names))))
            elif kind == "flush":
                conn.send(("flushed", gen, _pack(_own(pipe.flush(), names)), pipe.update_ns))
            elif kind == "build":
                gen, spec = payload
                names = spec[2]
                pipe = build(spec)
                conn.send(("ready", gen, []))
            else:
                return
    except (EOFError, OSError, KeyboardInterrupt):
        return
    except Exception as exc:  # a back-end's bug: this worker ends, the main process restarts it
        log.error("worker %s: %s: %s", "+".join(names), type(exc).__name__, str(exc).splitlines()[0][:200] if str(exc) else "")
        raise SystemExit(1) from None


def _own(outputs: list[Output], names: list[str]) -> list[Output]:
    """A worker's outputs of its own back-ends: its step detector's steps and refusals are the
    main process's too, and reported once, from there."""
    return [o for o in outputs if getattr(o, "estimator", None) in names]


class _Worker:
    """One worker process and the thread that reads its outputs (so neither side can block the
    other on a full pipe)."""

    def __init__(self, settings: dict, site, names: list[str], timing: bool) -> None:
        ctx = mp.get_context("spawn")  # no fork: the engine has device threads running
        self.names = names
        self.gen = 0  # generation of the back-ends whose outputs are wanted
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, (settings, site, names, timing)),
                                name=f"fieldnav-{'+'.join(names)}", daemon=True)
        self.proc.start()
        child.close()
        self.inbox: deque[Output] = deque()
        self.update_ns: dict[str, list[int]] = {}
        self.flushed = threading.Event()
        self.ready = threading.Event()
        self.dead = False
        self.restarts = 0  # of the worker this one replaces
        self._lock = threading.Lock()  # the generation and the inbox change together
        self._reader = threading.Thread(target=self._read, name=f"read-{self.proc.name}", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        try:
            while True:
                msg = self.conn.recv()
                with self._lock:
                    if msg[1] != self.gen:
                        continue  # the replaced back-ends'
                    self.inbox.extend(_unpack(msg[2]))
                if msg[0] == "ready":
                    self.ready.set()
                elif msg[0] == "flushed":
                    self.update_ns = msg[3]
                    self.flushed.set()
        except (EOFError, OSError):
            self.dead = True
            self.flushed.set()
            self.ready.set()

    def send(self, kind: str, payload=None) -> None:
        if self.dead:
            return
        try:
            self.conn.send((kind, payload))
        except (BrokenPipeError, OSError):
            self.dead = True

    def renew(self, settings: dict, site, timing: bool) -> None:
        """Fresh back-ends in the same process: what the old ones still send is dropped."""
        with self._lock:
            self.ready.clear()
            self.gen += 1
            self.inbox.clear()
            self.update_ns = {}
        self.send("build", (self.gen, (settings, site, self.names, timing)))

    def take(self) -> list[Output]:
        """The outputs received so far."""
        out = []
        while self.inbox:
            out.append(self.inbox.popleft())
        return out

    def stop(self) -> None:
        """Stop the process; the reader thread ends on its end of file (closing the pipe under
        a thread still reading it is not safe)."""
        self.send("stop")
        self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5.0)
        self._reader.join(timeout=5.0)
        self.conn.close()


class ParallelPipeline:
    """A :class:`Pipeline` whose back-ends run in ``groups`` (see :func:`plan`): the first group
    in this process, each other in a worker. Same calls and outputs as a Pipeline; the workers'
    outputs come with a later call (:meth:`poll` collects them without new input)."""

    def __init__(self, settings, site, groups: list[list[str]], mc=None, timing: bool = False,
                 reuse: ParallelPipeline | None = None) -> None:
        self._spec = (settings.to_dict(), site, timing)
        if groups[0]:
            self.local = type(settings).from_dict({**self._spec[0], "estimators": groups[0]}).build(site, mc, timing=timing)
        else:  # every back-end apart: this process still detects the steps
            self.local = Pipeline(site.frame, [], settings.pdr, lag=settings.lag, standing_gap=settings.standing_gap)
        # The workers of ``reuse`` (the pipeline this one replaces) that run the same back-ends
        # get fresh ones in place: a spawned interpreter costs 1–2 s of CPU before it can start.
        spare = {tuple(w.names): w for w in getattr(reuse, "workers", []) if not w.dead}
        self.workers = []
        for g in groups[1:]:
            w = spare.pop(tuple(g), None)
            if w is None:
                w = _Worker(*self._spec[:2], g, timing)
            else:
                w.renew(*self._spec)
            self.workers.append(w)
        if isinstance(reuse, ParallelPipeline):
            reuse.workers = list(spare.values())  # the rest stop with it
        self._pending: list = []
        self._t = float("nan")  # the newest message's time
        self.restarts = 0

    @property
    def stats(self):
        return self.local.stats

    @property
    def update_ns(self) -> dict[str, list[int]]:
        out = dict(self.local.update_ns)
        for w in self.workers:
            out.update(w.update_ns)
        return out

    def wait_ready(self, timeout: float = 60.0) -> bool:
        """Block until every worker has built its back-ends (a spawned interpreter imports gtsam
        and numpy first: 1–2 s); whether they all did in time."""
        return all(w.ready.wait(timeout) for w in self.workers)

    def push(self, msg: object) -> list[Output]:
        out = self.local.push(msg)
        self._pending.append(msg)
        t = getattr(msg, "t", None)
        self._t = t if isinstance(t, float) and math.isfinite(t) else self._t
        if len(self._pending) >= BATCH:
            self._send()
        return out + self._collect()

    def poll(self) -> list[Output]:
        """Send what is waiting and take what the workers have finished (call it every pump)."""
        self._send()
        return self._collect()

    def flush(self) -> list[Output]:
        out = self.local.flush()
        self._send()
        for w in self.workers:
            w.flushed.clear()
            w.send("flush")
        for w in self.workers:
            if not w.flushed.wait(FLUSH_TIMEOUT):
                log.warning("%s: no answer to the flush in %.0f s", w.proc.name, FLUSH_TIMEOUT)
            out += w.take()
        return out + self._collect()

    def run(self, messages: Iterable[object]) -> Iterator[Output]:
        for m in messages:
            yield from self.push(m)
        yield from self.flush()

    def close(self) -> None:
        for w in self.workers:
            w.stop()

    def _send(self) -> None:
        if not self._pending:
            return
        batch, self._pending = _pack(self._pending), []
        for w in self.workers:
            w.send("push", batch)

    def _collect(self) -> list[Output]:
        out: list[Output] = []
        for w in list(self.workers):
            out += w.take()
            if w.dead:
                out += self._restart(w)
        return out

    def _restart(self, w: _Worker) -> list[Output]:
        """A worker died: start a fresh one for its back-ends, up to MAX_RESTARTS times; say so
        once for each back-end."""
        w.stop()
        code = w.proc.exitcode
        i = self.workers.index(w)
        if w.restarts >= MAX_RESTARTS:
            del self.workers[i]
            log.error("%s stopped (exit code %s) for the %d. time; its back-ends stay stopped", w.proc.name, code, w.restarts + 1)
            why = f"its worker process stopped (exit code {code}) {w.restarts + 1} times; the back-end stays stopped"
        else:
            log.warning("%s stopped (exit code %s); restarting its back-ends afresh", w.proc.name, code)
            self.workers[i] = _Worker(*self._spec[:2], w.names, self._spec[2])
            self.workers[i].restarts = w.restarts + 1
            why = f"its worker process stopped (exit code {code}); restarted, the back-end starts afresh"
        self.restarts += 1
        return [Gating(self._t, name, "worker", Decision.REJECTED, why) for name in w.names]
