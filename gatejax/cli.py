"""Command-line edge shared by every script: argument types and the one-line error guard.

Every script's ``main`` is wrapped by :func:`guard`: an error the user can fix (a missing
dataset, a bad flag value, a folder that is not a checkpoint) is printed as one line
``error: ...`` on stderr with exit code 2 and no traceback. Set ``GATEJAX_TRACEBACK=1`` to
get the traceback instead (for debugging).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from typing import Callable, Sequence


class UsageError(ValueError):
    """A bad input the user can fix; its message names the culprit (flag, file, value)."""


def _parse_pair(text: str, what: str, example: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what} such as {example}, got {text!r}") from None
    if a <= 0 or b <= 0:
        raise argparse.ArgumentTypeError(f"{what} must be positive, got {text!r}")
    return a, b


def parse_size(text: str) -> tuple[int, int]:
    """``'160x120'`` -> ``(160, 120)`` (width x height)."""
    return _parse_pair(text, "WIDTHxHEIGHT", "160x120")


def parse_grid(text: str) -> tuple[int, int]:
    """``'3x4'`` -> ``(3, 4)`` (rows x columns)."""
    return _parse_pair(text, "ROWSxCOLS", "3x4")


def user_errors() -> tuple[type[BaseException], ...]:
    """Exception types that mean bad input rather than a bug (imported lazily: jax is heavy)."""
    from gatejax.checkpoint import CheckpointError
    from gatejax.data.audr import DatasetError

    types: list[type[BaseException]] = [UsageError, CheckpointError, DatasetError, FileNotFoundError,
                                         NotADirectoryError, IsADirectoryError, PermissionError]
    try:
        from gatejax.export import ExportError

        types.append(ExportError)
    except ImportError:
        pass
    try:
        import yaml

        types.append(yaml.YAMLError)
    except ImportError:
        pass
    return tuple(types)


def guard(main: Callable[[Sequence[str] | None], int]) -> Callable[[Sequence[str] | None], int]:
    """Wrap a script's ``main(argv) -> int``: user errors become ``error: ...`` and exit code 2."""

    @functools.wraps(main)
    def wrapped(argv: Sequence[str] | None = None) -> int:
        try:
            return main(argv)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130
        except Exception as e:  # noqa: BLE001 - filtered just below
            if os.environ.get("GATEJAX_TRACEBACK") or not isinstance(e, user_errors()):
                raise
            message = " ".join(str(e).split()) or type(e).__name__
            print(f"error: {message}", file=sys.stderr)
            return 2

    return wrapped
