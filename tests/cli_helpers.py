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


def install_example(example, tmp_path_factory, dist_name: str):
    """``examples/<example>`` pip-installed into a scratch folder, returned for PYTHONPATH.

    A copy is built, so the build leaves no build/ or egg-info in the repository.
    Offline first, with the build backend already installed; else pip may fetch
    setuptools and wheel into an isolated build environment (a fresh venv has neither).
    Skips when neither works.
    """
    import shutil
    import subprocess
    import sys

    import pytest

    try:
        pip = subprocess.run([sys.executable, "-m", "pip", "--version"], capture_output=True,
                             timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        pip = False
    if not pip:
        pytest.skip("pip is not available in this environment: cannot install the example plugin")
    target = tmp_path_factory.mktemp(f"{dist_name}-site")
    work = tmp_path_factory.mktemp(f"{dist_name}-src") / example.name
    shutil.copytree(example, work, ignore=shutil.ignore_patterns("build", "*.egg-info"))
    base = [sys.executable, "-m", "pip", "install", "--no-deps", "--disable-pip-version-check", "-q",
            "--target", str(target), str(work)]
    done = subprocess.run(base + ["--no-build-isolation", "--no-index"], capture_output=True,
                          text=True, timeout=300)
    if done.returncode != 0:
        done = subprocess.run(base, capture_output=True, text=True, timeout=600)
    if done.returncode != 0 and ("setuptools" in done.stderr or "bdist_wheel" in done.stderr) and \
            ("Could not find a version" in done.stderr or "No matching distribution" in done.stderr):
        pytest.skip("cannot get a build backend (setuptools, wheel) to install the example plugin")
    assert done.returncode == 0, done.stderr
    assert list(target.glob(f"{dist_name}-*.dist-info/entry_points.txt"))
    return target


def time_limit(seconds: int):
    """A context in which SIGALRM raises TimeoutError after ``seconds``: a test of a live
    path fails instead of hanging the suite."""
    import signal
    from contextlib import contextmanager

    @contextmanager
    def limit():
        def fail(signum, frame):
            raise TimeoutError(f"test exceeded its {seconds} s deadline")
        old = signal.signal(signal.SIGALRM, fail)
        signal.alarm(seconds)
        try:
            yield
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)
    return limit()
