"""Progress of long commands (bench, replay, import, record --simulate --fast, eval against the
batch): a rich bar on stderr while stderr is a terminal, nothing in a pipe, a log or with
``--quiet`` — so the numbers on stdout stay clean for scripts."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager


def wanted(quiet: bool = False) -> bool:
    """Whether to draw: not asked to be quiet, and someone is watching stderr."""
    return not quiet and sys.stderr.isatty()


@contextmanager
def progress(label: str, total: float, unit: str = "", quiet: bool = False) -> Iterator[Callable[..., None]]:
    """Yields ``update(completed, description="")``: ``completed`` in the units of ``total``
    (walk seconds, walks); a no-op when nothing is drawn. The bar goes when the work ends."""
    if not wanted(quiet) or not total > 0:
        yield lambda completed, description="": None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    fmt = "{task.completed:.0f}/{task.total:.0f}" + (f" {unit}" if unit else "")
    with Progress(TextColumn(f"[bold]{label}[/] " + "{task.description:<22}"), BarColumn(), TextColumn(fmt),
                  TimeElapsedColumn(), console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task("", total=total)

        def update(completed: float, description: str = "") -> None:
            bar.update(task, completed=min(completed, total), description=description)

        yield update


def walk_progress(label: str, t0: float, t1: float, quiet: bool = False):
    """:func:`progress` over a walk's seconds, as an ``on_input`` callback for
    :func:`fieldnav.runner.run_into` (a message's ``t`` says how far the walk has got)."""
    return _WalkProgress(label, t0, t1, quiet)


class _WalkProgress:
    def __init__(self, label: str, t0: float, t1: float, quiet: bool) -> None:
        self._cm = progress(label, t1 - t0, "s of walk", quiet)
        self.t0 = t0
        self._update: Callable[..., None] = lambda completed, description="": None
        self._shown = -1.0

    def __enter__(self) -> Callable[[object], None]:
        self._update = self._cm.__enter__()
        return self.on_input

    def __exit__(self, *exc) -> bool:
        self._cm.__exit__(*exc)
        return False

    def on_input(self, msg: object) -> None:
        done = getattr(msg, "t", self.t0) - self.t0
        if done - self._shown >= 1.0:  # once per walk second: a bar redraw per IMU sample would cost more than the work
            self._shown = done
            self._update(done)
