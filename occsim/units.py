"""How occsim writes quantities for people, in summaries and messages."""

from __future__ import annotations


def size(n: float) -> str:
    """A byte count in decimal units: ``512 B``, ``1.5 kB``, ``2.3 GB``."""
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return str(n)


def rate(count: float, seconds: float) -> float:
    """``count`` per second, 0 for no time at all."""
    return count / seconds if seconds > 0 else 0.0
