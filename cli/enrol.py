"""The ``facecast enrol``command (enrolment; see enrol/)."""

from __future__ import annotations


def add_commands(sub) -> None:
    """Adds ``facecast enrol`` to the subcommands ``sub``."""


def add_eval(esub) -> None:
    """No ``facecast eval`` subcommand of its own."""
