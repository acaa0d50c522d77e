"""Independent jobs (a bench's walks, a sweep's session replays) as tasks on Dask distributed.

A :class:`~distributed.LocalCluster` of one single-threaded worker process per core by default,
an existing cluster with ``scheduler="tcp://HOST:PORT"`` (its workers need fieldnav installed,
and for a sweep the sessions at the same paths), or in this process with ``serial``. Every
task is deterministic given its arguments, so the results are the same however they run; they
come back in the order given. A task that raises is reported by its name with its error and
the others are kept.
"""

from __future__ import annotations

import logging
import os
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from fieldnav.core.progress import progress


@dataclass
class Task:
    name: str  # what the operator reads when it fails ("world 1003 outdoor", a session's file)
    fn: Callable[..., Any]  # a module-level function (it is pickled to the workers)
    args: tuple = ()


@dataclass
class Outcome:
    name: str
    value: Any = None
    error: str | None = None  # the exception's last line, when the task failed


def _guarded(fn: Callable[..., Any], *args) -> tuple[Any, str | None]:
    """Run on the worker: an exception comes back as text, not as a lost batch."""
    try:
        return fn(*args), None
    except Exception as exc:  # noqa: BLE001 (any failure of one task is reported, the rest go on)
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return None, last


def run_tasks(tasks: Sequence[Task], scheduler: str | None = None, serial: bool = False,
              show: bool = True, label: str = "tasks", workers: int | None = None) -> list[Outcome]:
    """Every task's outcome, in the order given."""
    with progress(label, len(tasks), "tasks", quiet=not show) as update:
        if serial or (len(tasks) <= 1 and scheduler is None):  # one task: not worth a cluster
            out = []
            for i, t in enumerate(tasks):
                out.append(Outcome(t.name, *_guarded(t.fn, *t.args)))
                update(i + 1, t.name)
            return out
        return _on_dask(tasks, scheduler, update, workers)


def _on_dask(tasks: Sequence[Task], scheduler: str | None, update, workers: int | None) -> list[Outcome]:
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        n = workers or os.cpu_count() or 1
        # One single-threaded process per core: the back-ends hold the GIL, and gtsam's
        # smoother is not to be shared between threads. Dask's own logs only at CRITICAL: a
        # worker whose heartbeat races the scheduler's shutdown logged a traceback at ERROR
        # after the table was printed; a task's failure or a lost worker is reported anyway.
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.CRITICAL)
    client = Client(cluster if cluster is not None else scheduler)
    try:
        futures = [client.submit(_guarded, t.fn, *t.args, key=f"fieldnav-{i}-{t.name}", pure=False)
                   for i, t in enumerate(tasks)]
        index = {f.key: i for i, f in enumerate(futures)}
        out: list[Outcome | None] = [None] * len(tasks)
        for done, fut in enumerate(as_completed(futures), 1):
            i = index[fut.key]
            try:
                value, error = fut.result()
            except Exception as exc:  # noqa: BLE001 (a worker that died: its task is reported)
                value, error = None, f"worker lost: {exc}"
            out[i] = Outcome(tasks[i].name, value, error)
            update(done, tasks[i].name)
        return [o for o in out if o is not None]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def failures(outcomes: Sequence[Outcome]) -> list[str]:
    """One line per failed task."""
    return [f"{o.name}: {o.error}" for o in outcomes if o.error is not None]
