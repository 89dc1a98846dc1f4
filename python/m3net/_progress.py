"""Progress for long loops: a tqdm bar on a terminal, plain log lines when the output is redirected.

A redirected log (``m3net-train > train.out 2>&1``, CI, ``nohup``) must not fill with ``\\r``-redrawn
bars, so where the stream is not a TTY :func:`progress` prints one line now and then instead::

    eval semantickitti: 40/200 (20%), 12 s elapsed, ETA 48 s

``M3NET_PROGRESS=bar|plain|off`` overrides the choice (``plain`` is what tests use).
"""
from __future__ import annotations

import os
import sys
import time
from typing import IO, Iterable, Iterator, Optional, TypeVar

__all__ = ["format_seconds", "progress", "progress_mode"]

T = TypeVar("T")
_MODES = ("bar", "plain", "off")


def format_seconds(seconds: float) -> str:
    """``42 s``, ``3 min 05 s``, ``2 h 07 min``."""
    seconds = max(float(seconds), 0.0)
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes, secs = divmod(int(round(seconds)), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


def progress_mode(stream: Optional[IO] = None, enabled: bool = True) -> str:
    """``bar`` (stream is a terminal), ``plain`` (redirected) or ``off``; ``$M3NET_PROGRESS`` wins."""
    if not enabled:
        return "off"
    forced = os.environ.get("M3NET_PROGRESS", "").strip().lower()
    if forced in _MODES:
        return forced
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    try:
        return "bar" if isatty is not None and isatty() else "plain"
    except ValueError:  # a closed stream
        return "plain"


def _plain(iterable: Iterable[T], total: Optional[int], desc: str, stream: IO, interval: float, unit: str) -> Iterator[T]:
    start = last = time.perf_counter()
    step = max(total // 10, 1) if total else None  # a line at every 10 %, and at least every `interval` s
    done = 0
    for item in iterable:
        yield item
        done += 1
        now = time.perf_counter()
        finished = total is not None and done >= total
        if not (finished or (step and done % step == 0) or now - last >= interval):
            continue
        last = now
        elapsed = now - start
        if total:
            eta = elapsed / done * (total - done)
            text = f"{desc}: {done}/{total} {unit} ({100 * done / total:.0f}%), {format_seconds(elapsed)} elapsed"
            text += "" if finished else f", ETA {format_seconds(eta)}"
        else:
            text = f"{desc}: {done} {unit}, {format_seconds(elapsed)} elapsed"
        print(text, file=stream, flush=True)


def progress(iterable: Iterable[T], total: Optional[int] = None, desc: str = "", enabled: bool = True,
             stream: Optional[IO] = None, interval: float = 30.0, unit: str = "it", leave: bool = False) -> Iterable[T]:
    """``iterable`` with progress on ``stream`` (default stderr): a tqdm bar, plain lines or nothing.

    Plain lines come at every 10 % of ``total`` and at least every ``interval`` seconds, plus one when
    the loop finishes.
    """
    stream = sys.stderr if stream is None else stream
    if total is None:
        try:
            total = len(iterable)  # type: ignore[arg-type]
        except TypeError:
            total = None
    mode = progress_mode(stream, enabled)
    if mode == "off":
        return iterable
    if mode == "plain":
        return _plain(iterable, total, desc, stream, interval, unit)
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, file=stream, dynamic_ncols=True, leave=leave, unit=unit)
