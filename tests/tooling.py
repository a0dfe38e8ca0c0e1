"""What the tests start: the scripts under tools/ as modules (tools/ is not a package), and
python-can's own logger as a process."""

from __future__ import annotations

import importlib.util
import signal
import subprocess
import sys
from pathlib import Path
from types import ModuleType

TOOLS = Path(__file__).resolve().parent.parent / "tools"


def load_tool(name: str) -> ModuleType:
    """``tools/<name>.py`` imported once as the module ``name``."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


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
