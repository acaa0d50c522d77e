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


@contextmanager
def walk_progress(label: str, t0: float, t1: float, quiet: bool = False) -> Iterator[Callable[[object], None]]:
    """:func:`progress` over a walk's seconds; yields an ``on_input`` callback for
    :func:`fieldnav.engine.runner.run_into` (a message's ``t`` says how far the walk has got)."""
    with progress(label, t1 - t0, "s of walk", quiet) as update:
        shown = -1.0

        def on_input(msg: object) -> None:
            nonlocal shown
            done = getattr(msg, "t", t0) - t0
            if done - shown >= 1.0:  # once per walk second: a redraw per IMU sample would cost more than the work
                shown = done
                update(done)

        yield on_input
