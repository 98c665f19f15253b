"""Exceptions said in one line, for the command line's messages and the report's notes."""

from __future__ import annotations

__all__ = ["one_line"]


def one_line(exc: BaseException, limit: int | None = None) -> str:
    """"Type: message" on one line (at most ``limit`` characters); a SystemExit says that
    sys.exit was called, with its code."""
    if isinstance(exc, SystemExit):
        text = f"it called sys.exit({exc.code!r})"
    else:
        text = f"{type(exc).__name__}: " + " ".join(str(exc).split())
    return text if limit is None or len(text) <= limit else text[:limit - 1] + "…"
