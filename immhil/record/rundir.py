"""Run directories: where a command writes a run, never over an earlier one (issue 28).

:func:`claim_run_dir` is the one place that decides where a command's files go:

* without ``--out``, a new directory ``runs/<command>-<UTC time YYYYmmdd-HHMMSSZ>`` (``-2``,
  ``-3``, ... if that exists: it is created with ``mkdir`` that fails on an existing one, so
  two runs started in the same second never share one);
* an ``--out`` that does not exist or is empty is used; a non-empty one is refused
  (:class:`~immhil.errors.ConfigError`, exit status 2) unless ``overwrite``: then it is
  cleared first, so no stale file of the earlier run survives, but only if it looks like a
  run directory (:func:`looks_like_a_run`: the marker file :data:`MARKER`, or a file that only
  a run writes, :data:`RUN_FILES`), so that a home directory given by mistake is never emptied;
* the free space is checked against what the run will write (``needed``, the caller's
  estimate, plus :data:`RESERVE_BYTES`) before anything else happens
  (:class:`~immhil.errors.OutputError`, exit status 5);
* the marker :data:`MARKER` is written at once, padded to :data:`RESERVE_BYTES`: a directory
  that cannot be written (read-only, full) is refused before the bus is touched, and the
  padding holds the space for the files written at the end of a run (``metrics.json``), which
  :meth:`RunDir.release` hands back just before they are written, also when the disk filled up
  during the run.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from immhil.errors import ConfigError, OutputError

__all__ = [
    "MARKER",
    "RESERVE_BYTES",
    "RUN_FILES",
    "RUNS_ROOT",
    "RunDir",
    "claim_run_dir",
    "format_bytes",
    "looks_like_a_run",
    "output_error",
]

MARKER = ".immhil-run"
"""The file that makes a directory an immhil run directory (JSON: command, start time)."""
RUN_FILES = (MARKER, "metrics.json", "cycles.csv", "montecarlo.json", "identify.json",
             "results.md")  # fmt: skip
"""Files only an immhil run writes: a directory holding one of them may be cleared by
``--overwrite`` (the marker, or the result file of a run made before the marker existed)."""
RUNS_ROOT = Path("runs")
"""Where the new run directories go (relative to the working directory)."""
RESERVE_BYTES = 64 * 1024
"""Space held by the marker for the files written at the end of a run: ``metrics.json`` of
a form-injection run over the bus is 3.2 kB (measured), a run's summary files are smaller."""


def format_bytes(n: int) -> str:
    """``1234567`` -> ``'1.2 MB (1234567 bytes)'``."""
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit} ({n} bytes)"
    return f"{n} bytes"


def output_error(path: Path | str, err: OSError, doing: str = "writing") -> OutputError:
    """One line for an ``OSError`` of a run's file: ``writing runs/x/cycles.csv failed: No
    space left on device``."""
    why = err.strerror or str(err) or type(err).__name__
    return OutputError(f"{doing} {path} failed: {why}", path=str(path), errno=err.errno)


def looks_like_a_run(path: Path) -> bool:
    """Whether ``path`` holds an immhil run (a file of :data:`RUN_FILES` at its top)."""
    return any((path / name).is_file() for name in RUN_FILES)


@dataclass(frozen=True)
class RunDir:
    """A claimed run directory.

    Attributes
    ----------
    path
        The directory.
    new
        It was made for this run (no ``--out`` given): the command says where it is.
    """

    path: Path
    new: bool

    @property
    def marker(self) -> Path:
        """The marker file (:data:`MARKER`)."""
        return self.path / MARKER

    def release(self) -> None:
        """Hand back the reserve: the marker is cut to its JSON (a truncation needs no
        space), so ``metrics.json`` finds room even on a disk that filled up during the run.
        Idempotent; a marker that is gone is no error."""
        try:
            text = self.marker.read_bytes()
            end = text.find(b"\n") + 1
            if 0 < end < len(text):
                os.truncate(self.marker, end)
        except OSError:
            pass


def _new_dir(root: Path, command: str, now: _dt.datetime) -> Path:
    """``root/<command>-<UTC time>[-n]``, created (``mkdir`` fails on an existing one)."""
    stamp = now.astimezone(_dt.UTC).strftime("%Y%m%d-%H%M%SZ")
    root.mkdir(parents=True, exist_ok=True)
    for n in range(1, 1000):
        path = root / (f"{command}-{stamp}" + (f"-{n}" if n > 1 else ""))
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise OutputError(f"{root}: 999 runs of '{command}' in one second", path=str(root))


def _existing(path: Path) -> Path:
    """The nearest existing directory at or above ``path`` (for its free space)."""
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _refuse_to_clear(path: Path) -> None:
    """Raise unless ``path`` may be emptied by ``--overwrite``."""
    real = path.resolve()
    home = Path.home().resolve()
    cwd = Path.cwd().resolve()
    if real in (Path(real.anchor), home) or real == cwd or real in cwd.parents:
        raise ConfigError(
            f"--overwrite does not empty {path}: it is the root, the home or the working "
            "directory (or above it); give a run directory"
        )
    if not looks_like_a_run(path):
        raise ConfigError(
            f"--overwrite does not empty {path}: it holds no immhil run (no {MARKER}, "
            "metrics.json or cycles.csv at its top); remove it yourself or give another --out"
        )


def _clear(path: Path) -> None:
    """Remove everything inside ``path`` (links are removed, never followed)."""
    for entry in path.iterdir():
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def _check_space(path: Path, needed: int) -> None:
    """Refuse a read-only file system, then one with less than ``needed`` bytes free."""
    where = _existing(path)
    if os.statvfs(where).f_flag & os.ST_RDONLY:
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
    free = shutil.disk_usage(where).free
    if free < needed:
        raise OutputError(
            f"not enough space for {path}: {format_bytes(free)} free, {format_bytes(needed)} "
            "needed (estimate of what the run writes); free some space or give another --out",
            path=str(path), errno=errno.ENOSPC,
        )  # fmt: skip


def claim_run_dir(
    out: str | Path | None,
    command: str,
    *,
    overwrite: bool = False,
    needed: int = 0,
    reserve: int = RESERVE_BYTES,
    now: _dt.datetime | None = None,
    root: Path = RUNS_ROOT,
) -> RunDir:
    """The run directory of one run of ``command`` (module docstring).

    Parameters
    ----------
    out
        ``--out``, or None for a new directory under ``root``.
    overwrite
        ``--overwrite``: clear a non-empty ``out`` that holds a run.
    needed
        Bytes the run will write (the command's estimate); with ``reserve`` checked against
        the free space of the disk.
    now
        The run's start (default: now), for the name of a new directory.

    Raises
    ------
    ConfigError
        ``out`` is a file, or non-empty without ``overwrite``, or not a run directory to clear.
    OutputError
        Not enough free space, or the directory cannot be created or written.
    """
    total = needed + reserve
    path = Path(out) if out is not None else None
    try:
        if path is None:
            _check_space(root, total)
            rd = RunDir(_new_dir(root, command, now or _dt.datetime.now(_dt.UTC)), True)
        else:
            if path.exists() and not path.is_dir():
                raise ConfigError(f"--out {path} is a file, not a directory")
            if path.is_dir() and any(path.iterdir()):
                if not overwrite:
                    what = "an immhil run" if looks_like_a_run(path) else "files"
                    raise ConfigError(
                        f"--out {path} already holds {what}: give a new directory, or "
                        "--overwrite to replace the run in it"
                    )
                _refuse_to_clear(path)
                _clear(path)
            _check_space(path, total)
            path.mkdir(parents=True, exist_ok=True)
            rd = RunDir(path, False)
        _write_marker(rd.marker, command, reserve)
    except OSError as err:
        where = Path(err.filename) if err.filename else (path or root)
        raise output_error(where, err, "creating") from None
    return rd


def _write_marker(marker: Path, command: str, reserve: int) -> None:
    from immhil import __version__

    head = json.dumps({
        "immhil": __version__, "command": command,
        "started_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }).encode() + b"\n"  # fmt: skip
    with marker.open("wb") as f:
        f.write(head + b" " * max(reserve - len(head), 0))
