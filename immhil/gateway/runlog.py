"""The gateway's logs, written by a thread off the loop's hot path (docs/design.md section 4).

:class:`RunLogger` writes the frame log, the safety events to ``events.csv`` and the run record
to ``cycles.csv`` (:class:`~immhil.record.cycles.CyclesWriter`).

The frame log is a *tap*: a bus of its own (a plain, unfiltered listener on the gateway's
channel, :func:`~immhil.gateway.session.open_frame_tap`) that the writer thread reads and writes
to a python-can log (candump ``.log`` by default, ``.asc``/``.blf`` by extension) in the order
the bus delivers the frames, with their own timestamps, channel and direction (``is_rx``).
It holds what a third-party logger on the bus would hold: the gateway's SYNC and RPDO, the
TPDOs, and the service traffic (NMT, SDO, heartbeat, EMCY) of bring-up, cycle and shut-down;
error frames of the tap's own receiver (an overrun: frames lost) are logged and counted. The
loop never touches a frame for the log; it only enqueues events, and the rows it writes into
its :class:`~immhil.record.run.RunRecord` are picked up by the writer thread from the record
itself (:meth:`RunLogger.follow`). All files are flushed in bounded intervals and closed on
exit.

A write that fails (``OSError``: ENOSPC on a full disk, EROFS, EIO) kills no thread and raises
nothing: the file that failed is written no more (the others go on, the tap is still read and
its frames counted as dropped), the first failure is kept in :attr:`RunLogger.failure` (an
:class:`~immhil.errors.OutputError` naming the file) and said in one log line. The loop polls
it every cycle and ends the cycle with the controlled ramp-down
(:class:`~immhil.gateway.loop.EndReason` ``WRITE_FAILED``); the command says so in its outcome
line and exits with status 5 (docs/faults.md).
"""

from __future__ import annotations

import contextlib
import csv
import logging
import queue
import threading
import time
from pathlib import Path, PurePath

import can

from immhil.errors import ConfigError, OutputError
from immhil.gateway.safety import SafetyEvent
from immhil.record.cycles import CyclesWriter, row_bytes
from immhil.record.run import RunRecord
from immhil.record.rundir import output_error
from immhil.record.schema import GATEWAY_COLUMNS

log = logging.getLogger(__name__)

FRAME_LOG_SUFFIXES = (".log", ".asc", ".blf")
"""The frame log formats: candump ``.log``, Vector ``.asc``, binary ``.blf``."""

FRAMES_PER_CYCLE = 9
"""Frames on the bus per cycle, for the size estimate (:func:`log_bytes`): SYNC, the TPDOs,
the RPDO, heartbeats; 8.4 measured (23309 frames in a 2761-cycle form-injection run)."""
SERVICE_FRAMES = 2000
"""Frames of bring-up and shut-down (NMT, SDO, heartbeats while waiting), generously."""
FRAME_BYTES = {".log": 40, ".asc": 80, ".blf": 48}
"""Bytes per frame of each format (the channel name comes on top in ``.log``): candump lines
were 49-63 bytes with a 20-character channel; an ASC line is longer, a BLF object 48 bytes
before compression."""
EVENT_BYTES_PER_CYCLE = 8
"""``events.csv`` per cycle: a held cycle is a line of ~40 bytes; a clean run has none."""


def log_bytes(cycles: int, frame_log: str | None = "frames.log", channel: str = "") -> int:
    """What a :class:`RunLogger` writes for a run of at most ``cycles`` cycles [bytes]: the
    rows of ``cycles.csv`` (:func:`~immhil.record.cycles.row_bytes`), the frame log (None: no
    frame log), ``events.csv``; the estimate of the free-space check before bring-up."""
    total = cycles * (row_bytes(GATEWAY_COLUMNS) + EVENT_BYTES_PER_CYCLE)
    if frame_log is not None:
        per_frame = FRAME_BYTES[PurePath(frame_log).suffix.lower()]
        if PurePath(frame_log).suffix.lower() == ".log":
            per_frame += len(channel)
        total += (cycles * FRAMES_PER_CYCLE + SERVICE_FRAMES) * per_frame
    return total


_STOP = object()
_BATCH_MAX = 4096  # frames per batch: a flood of frames still lets events and rows through


def frame_log_name(name: str) -> str:
    """Check the file name of a frame log; returns it.

    Raises
    ------
    ConfigError
        Unless ``name`` is a plain file name (no directory) ending in ``.log``, ``.asc`` or
        ``.blf``.
    """
    p = PurePath(name)
    if not name or p.name != name or name in (".", ".."):
        raise ConfigError(
            "must be a file name inside the run directory (no directory part)",
            key="frame log",
            value=name,
        )
    if p.suffix.lower() not in FRAME_LOG_SUFFIXES or p.stem == "":
        raise ConfigError(
            f"must end in {', '.join(FRAME_LOG_SUFFIXES)} (candump, Vector ASC, BLF)",
            key="frame log",
            value=name,
        )
    return name


class _Follow:
    """Queue item: start (``record``) or end (``None``) writing a record's rows."""

    __slots__ = ("record",)

    def __init__(self, record: RunRecord | None) -> None:
        self.record = record


class RunLogger:
    """Frame log (read from a tap bus), ``events.csv`` and ``cycles.csv`` written by a thread.

    Parameters
    ----------
    out_dir
        Directory for the frame log, ``cycles.csv`` and ``events.csv``.
    frame_log
        File name of the frame log; its extension picks the format (``.log`` candump,
        ``.asc``, ``.blf``; :func:`frame_log_name`).
    flush_s
        The files are flushed at least this often: a crash loses at most this interval.
    tap
        The bus the frame log is read from: a listener of its own on the gateway's channel,
        opened before the gateway's buses. The logger owns it from here on: :meth:`close`
        shuts it down (a failing constructor too). None: no frame log is written
        (:attr:`frames_path` is None).
    batch_s
        After a batch of frames the thread sleeps this long, so that the next batch builds up
        (one wake-up and one GIL hand-over per batch, not per frame); the tap's receive buffer
        holds far more than that.
    drain_s
        :meth:`close` reads what is still buffered in the tap for at most this long.

    Attributes
    ----------
    frames_logged, error_frames
        Frames written to the frame log, and how many of them were error frames (a receiver
        overrun of the tap: the bus went on, the log lost frames there).
    failure
        The first write that failed (an :class:`~immhil.errors.OutputError` naming the file),
        None while every write succeeded (module docstring).
    frames_dropped
        Frames read from the tap after the frame log failed (not written).
    """

    def __init__(
        self,
        out_dir: Path,
        frame_log: str = "frames.log",
        flush_s: float = 0.2,
        *,
        tap: can.BusABC | None = None,
        batch_s: float = 0.01,
        drain_s: float = 1.0,
    ) -> None:
        self._writer: can.Listener | None = None
        opened: list = []  # closed again if the constructor fails
        try:
            frame_log_name(frame_log)
            self.out_dir = Path(out_dir)
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self.frames_path = self.out_dir / frame_log if tap is not None else None
            self.csv_path = self.out_dir / "cycles.csv"
            self.events_path = self.out_dir / "events.csv"
            if tap is not None:
                self._writer = can.Logger(str(self.frames_path))
                opened.append(self._writer.stop)
            self._cycles = CyclesWriter(self.csv_path, GATEWAY_COLUMNS)
            opened.append(self._cycles.close)
            self._events_file = self.events_path.open("w", newline="")
            opened.append(self._events_file.close)
            self._events = csv.writer(self._events_file)
            self._events.writerow(["cycle", "kind", "detail"])
        except BaseException as err:
            if tap is not None:
                tap.shutdown()
            for close in opened:
                with contextlib.suppress(OSError):
                    close()
            if isinstance(err, OSError):  # a read-only or full directory: one line
                raise output_error(err.filename or self.out_dir, err) from None
            raise
        self.flush_s, self.batch_s, self.drain_s = flush_s, batch_s, drain_s
        self._bus = tap  # owned: shut down in close()
        self._tap = tap  # read by the thread; None once reading it failed
        self.tap_counters: dict[str, int] = {}
        self.tap_error: str | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.failure: OutputError | None = None
        self._failed: set[Path] = set()  # the files written no more
        self.frames_dropped = 0
        self._record: RunRecord | None = None
        self._written = 0  # rows of the followed record in cycles.csv
        self.events_logged = 0
        self.frames_logged = 0
        self.error_frames = 0
        self._thread = threading.Thread(target=self._run, name="immhil-log", daemon=True)
        self._closed = False
        self._thread.start()

    @property
    def rows_logged(self) -> int:
        """Rows written to ``cycles.csv`` so far (over every followed record)."""
        return self._cycles.rows

    def event(self, ev: SafetyEvent) -> None:
        """Enqueue a safety event for ``events.csv`` (a rejected frame, a trip, a stop)."""
        self._q.put(ev)

    def follow(self, record: RunRecord | None) -> None:
        """Append the rows of ``record`` to ``cycles.csv`` as the loop writes them; None: the
        record is complete (its remaining rows are written, then it is no longer read)."""
        self._q.put(_Follow(record))

    def summary(self) -> dict | None:
        """For ``metrics["frame_log"]``: file, frames, error frames (and the tap's receive
        counters ``rx_overruns``/``rx_lost`` where the transport has them); None without a
        tap."""
        if self.frames_path is None:
            return None
        s = {
            "file": str(self.frames_path),
            "frames": self.frames_logged,
            "error_frames": self.error_frames,
            **self.tap_counters,
        }
        if self.tap_error is not None:
            s["tap_error"] = self.tap_error
        if self.frames_path in self._failed:
            s["frames_dropped"] = self.frames_dropped
        return s

    def _fail(self, path: Path | None, err: OSError) -> None:
        """A write to ``path`` failed: it is written no more; the first failure is kept and
        said in one line (module docstring)."""
        if path is None or path in self._failed:
            return
        self._failed.add(path)
        if self.failure is None:
            self.failure = output_error(path, err)
            then = "the logs are incomplete" if self._closed else "the cycle stops (ramp-down)"
            log.error("%s: %s", self.failure, then)

    # -- the writer thread ----------------------------------------------------------------------
    def _rows(self) -> None:
        rec = self._record
        if rec is not None:
            n = rec.derive()
            if self.csv_path not in self._failed:
                try:
                    self._cycles.write(rec.arrays(), self._written, n)
                except OSError as err:
                    self._fail(self.csv_path, err)
            self._written = n

    def _write_frame(self, msg: can.Message) -> None:
        assert self._writer is not None, "frames come only from the tap, which has a writer"
        if self.frames_path in self._failed:
            self.frames_dropped += 1
            return
        try:
            self._writer.on_message_received(msg)
        except OSError as err:
            self._fail(self.frames_path, err)
            self.frames_dropped += 1
            return
        self.frames_logged += 1
        if msg.is_error_frame:
            self.error_frames += 1

    def _tap_failed(self, err: Exception) -> None:
        self.tap_error = str(err) or type(err).__name__
        log.warning("frame log: reading the bus failed (%s): the frame log ends here", err)
        self._tap = None

    def _drain(self, limit: int, until: float | None = None) -> int:
        """Write what the tap holds (up to ``limit`` frames, or until ``until``); returns the
        number of frames written."""
        tap, n = self._tap, 0
        if tap is None:
            return 0
        recv, write = tap.recv, self._write_frame
        while n < limit:
            try:
                msg = recv(0)
            except (can.CanError, OSError) as err:  # the bus, not a file (_write_frame's)
                self._tap_failed(err)
                break
            if msg is None:
                break
            write(msg)
            n += 1
            if until is not None and not n & 0xFF and time.monotonic() > until:
                break
        return n

    def _wait(self) -> list:
        """Idle: block until a frame (written here) or a queue item (returned) arrives."""
        tap = self._tap
        if tap is None:
            try:
                return [self._q.get(timeout=self.flush_s)]
            except queue.Empty:
                return []
        try:
            msg = tap.recv(min(self.flush_s, 0.05))
        except (can.CanError, OSError) as err:
            self._tap_failed(err)
            return []
        if msg is not None:
            self._write_frame(msg)
        return []

    def _handle(self, batch: list) -> bool:
        """Write the queued events and switch records; True if the stop item came."""
        for item in batch:
            if item is _STOP:
                return True
            if isinstance(item, SafetyEvent):
                if self.events_path in self._failed:
                    continue
                try:
                    self._events.writerow([item.k, item.kind, item.detail])
                except OSError as err:
                    self._fail(self.events_path, err)
                    continue
                self.events_logged += 1
            else:  # _Follow: finish the current record, start the next
                self._rows()
                self._record, self._written = item.record, 0
        return False

    def _run(self) -> None:
        last_flush = time.monotonic()
        pending: list = []
        while True:
            batch = pending
            while True:  # take what has queued up: one wake-up per batch, not per item
                try:
                    batch.append(self._q.get_nowait())
                except queue.Empty:
                    break
            stop = self._handle(batch)
            n = self._drain(_BATCH_MAX)
            if stop:  # what the bus delivered before close() is in the tap already
                self._drain(1 << 20, time.monotonic() + self.drain_s)
                self._rows()
                self._flush()
                return
            self._rows()
            busy = bool(batch) or n > 0
            now = time.monotonic()
            if now - last_flush >= self.flush_s or not busy:
                self._flush()
                last_flush = now
            if busy:
                pending = []
                time.sleep(self.batch_s)  # let the next batch build up (fewer GIL hand-overs)
            else:
                pending = self._wait()

    def _files(self) -> list[tuple[Path | None, object]]:
        """(path, what flushes or closes it) of the three files."""
        return [(self.csv_path, self._cycles), (self.events_path, self._events_file),
                (self.frames_path, self._writer)]  # fmt: skip

    def _flush(self) -> None:
        for path, f in self._files():
            if path in self._failed:
                continue
            flush = getattr(getattr(f, "file", f), "flush", None)  # can.Logger: its file
            try:
                if flush is not None:
                    flush()
            except OSError as err:
                self._fail(path, err)

    def close(self) -> None:
        """Write what is queued and what the tap still holds (bounded by ``drain_s``), flush
        and close the files, shut the tap down (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._q.put(_STOP)
        self._thread.join(timeout=10.0 + self.drain_s)
        tap, self._bus, self._tap = self._bus, None, None
        for path, f in self._files():
            if f is None:
                continue
            try:
                if isinstance(f, can.Listener):
                    f.stop()
                else:
                    f.close()  # type: ignore[attr-defined]
            except OSError as err:  # the last buffer did not fit either
                self._fail(path, err)
        if tap is not None:
            for name in ("rx_overruns", "rx_lost"):
                value = getattr(tap, name, None)
                if isinstance(value, int):
                    self.tap_counters[name] = value
            tap.shutdown()


__all__ = ["FRAME_LOG_SUFFIXES", "RunLogger", "frame_log_name", "log_bytes"]
