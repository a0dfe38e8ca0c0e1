"""What the tests start as a process: python-can's own logger; and a small tmpfs for a full
disk. (The tools under tools/ are a package: the tests import them as ``tools.<name>``, the
repository root being on the path by pyproject's ``pythonpath``.)"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest


def _interruptible() -> None:
    """In the child before exec: Ctrl-C stops it, even where the test run ignores SIGINT (a
    background job of a non-interactive shell does, and an ignored signal stays ignored across
    exec: the logger would then never flush its file and be killed with its last frames)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_can_logger(channel: str, path: Path | str, *extra: str) -> subprocess.Popen:
    """``python -m can.logger -i immhil_unix -c channel -f path *extra``, returned once its bus
    is open (it prints that line first); stop it with SIGINT, which makes it flush its file."""
    p = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "immhil_unix", "-c", channel, "-f",
         str(path), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_interruptible,
    )  # fmt: skip
    assert p.stdout is not None and p.stderr is not None
    line = p.stdout.readline()
    if "UnixCanBus" not in line:
        p.kill()
        raise AssertionError(f"can.logger did not start: {line}{p.stderr.read()}")
    return p


@contextlib.contextmanager
def tmpfs(path: Path, size: str, *options: str) -> Iterator[Path]:
    """A tmpfs of ``size`` mounted on ``path`` (skips the test where mounting is not
    allowed); unmounted after."""
    path.mkdir(parents=True, exist_ok=True)
    opts = ",".join((f"size={size}", *options))
    try:
        r = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
    except OSError as err:
        pytest.skip(f"no mount here: {err}")
    if r.returncode != 0:
        pytest.skip(f"mount -t tmpfs not allowed here: {r.stderr.strip()}")
    try:
        yield path
    finally:
        if subprocess.run(["umount", str(path)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)
