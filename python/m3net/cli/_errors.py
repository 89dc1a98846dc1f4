"""How every m3net command reports a user error: one ``<prog>: error: <message>`` line, exit code 2
(and a warning as one ``<prog>: warning: <message>`` line)."""
from __future__ import annotations

import argparse
import math
import sys
from contextlib import contextmanager
from typing import Iterator

__all__ = ["MAX_IMAGE_SIDE", "check_bev_size", "cli_errors", "cli_warning", "count_arg", "describe_os_error",
           "positive_float_arg"]

MAX_IMAGE_SIDE = 20_000  # pixels: a bird's-eye view larger than this is a mistyped extent or resolution


def count_arg(minimum: int = 0):
    """An argparse ``type``: an integer >= ``minimum`` (argparse reports anything else in one line)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def positive_float_arg(text: str) -> float:
    """An argparse ``type``: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def check_bev_size(parser: argparse.ArgumentParser, extent: float, resolution: float) -> None:
    """Refuse (``parser.error``) a bird's-eye view whose image would be absurdly large, before any work."""
    side = 2 * extent / resolution
    if side > MAX_IMAGE_SIDE:
        parser.error(f"--bev-extent {extent:g} at --bev-resolution {resolution:g} is a {side:.3g}-pixel-wide image "
                     f"(at most {MAX_IMAGE_SIDE}); use a smaller extent or a coarser resolution")


def cli_warning(prog: str):
    """A ``warn(message)`` callback printing ``<prog>: warning: <message>`` to stderr."""
    return lambda message: print(f"{prog}: warning: {message}", file=sys.stderr)


@contextmanager
def cli_errors(prog: str) -> Iterator[None]:
    """Turn user errors (bad config keys, missing datasets/checkpoints, bad files, no CUDA) into one clear line."""
    from m3net.config import ConfigError
    from m3net.data.feature_cache import FeatureCacheError
    from m3net.data.scan import DataFormatError
    from m3net.engine.checkpoint import CheckpointError
    from m3net.engine.data_roots import DatasetRootError
    from m3net.engine.run_dir import RunDirError
    from m3net._safe_io import UnsafePathError

    # A POSIX file name is bytes and need not be UTF-8 (Python holds it with surrogates): printed to
    # a strict UTF-8 stdout, such a name would raise UnicodeEncodeError after the work is done.
    # Escaped instead, as Python's stderr always does.
    stdout = sys.stdout
    strict = getattr(stdout, "errors", None) == "strict" and hasattr(stdout, "reconfigure")
    if strict:
        stdout.reconfigure(errors="backslashreplace")
    try:
        yield
    except (ConfigError, CheckpointError, DatasetRootError, DataFormatError, RunDirError, FileNotFoundError,
            FeatureCacheError, UnsafePathError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    except OSError as exc:  # a read-only folder, a full disk, a path component that is a file ...
        print(f"{prog}: error: {describe_os_error(exc)}", file=sys.stderr)
        raise SystemExit(2) from None
    except RuntimeError as exc:
        if "CUDA is not available" in str(exc) or "CUDA device" in str(exc):
            print(f"{prog}: error: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
        raise
    finally:
        if strict:
            stdout.reconfigure(errors="strict")


def describe_os_error(exc: OSError) -> str:
    """One line: the path and the cause (``errno``'s words; a full disk said so plainly)."""
    import errno

    where = exc.filename if exc.filename is not None else ""
    if exc.filename2 is not None:
        where = f"{where} -> {exc.filename2}"
    cause = exc.strerror or str(exc) or type(exc).__name__
    if exc.errno == errno.ENOSPC:
        cause = "no space left on the disk (free some space, or write elsewhere)"
    elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        cause = f"{cause} (the folder is not writable by this user, or read-only)"
    text = f"{where}: {cause}" if where else cause
    return " ".join(str(text).split())
