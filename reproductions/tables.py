"""Markdown tables for the reproduction suites (``tvf bench``) and the timing scripts under ``bench/``.

Lives in the installed package so that an installed ``tvf`` can run its own
suites; ``bench/timing.py`` re-exports it for the timing scripts (the installed code never imports ``bench``).
"""
from __future__ import annotations

__all__ = ["md_table"]


def md_table(headers: list[str], rows: list[list]) -> str:
    """A GitHub-flavoured Markdown table (cells converted with ``str``)."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"
