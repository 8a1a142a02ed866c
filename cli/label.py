"""The ``facecast label``command (enrolment; see enrol/)."""

from __future__ import annotations


def add_commands(sub) -> None:
    """Adds ``facecast label`` to the subcommands ``sub``."""


def add_eval(esub) -> None:
    """No ``facecast eval`` subcommand of its own."""
