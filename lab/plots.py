"""Plotting is the optional extra `sixaxis[plots]` (matplotlib), not a core dependency.

`pyplot()` returns matplotlib's pyplot on the non-interactive Agg backend (services
and CI have no screen), or raises `PlotsUnavailable` whose message says how to
install it; the tools catch it, say so in one line, and still write their numbers.
"""

from __future__ import annotations

from types import ModuleType

INSTALL_HINT = "pip install 'sixaxis[plots]' (matplotlib)"


class PlotsUnavailable(RuntimeError):
    """matplotlib is not installed."""

    def __init__(self) -> None:
        super().__init__(f"plots skipped: matplotlib is not installed; {INSTALL_HINT}")


def pyplot() -> ModuleType:
    try:
        import matplotlib
    except ImportError as exc:
        raise PlotsUnavailable() from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def available() -> bool:
    try:
        pyplot()
    except PlotsUnavailable:
        return False
    return True
