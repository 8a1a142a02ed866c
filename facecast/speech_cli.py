"""The speech commands of the facecast CLI (filled in by its issue)."""

from __future__ import annotations


def add_commands(subparsers) -> None:
    """Add this area's top-level commands to the CLI."""


def add_eval(eval_subparsers) -> None:
    """Add this area's `facecast eval ...` commands."""
