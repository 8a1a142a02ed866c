"""Helpers the test modules share (not tests themselves)."""

from __future__ import annotations


def run_cli(argv, capsys):
    """``facecast argv`` in process: (exit code, stdout, stderr)."""
    from facecast.cli.main import main

    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:              # argparse reports usage errors this way
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err
