"""The gateway's logs, written by a thread off the loop's hot path (docs/design.md section 4).

:class:`RunLogger` writes every frame to a python-can log (candump ``.log`` by default,
``.asc``/``.blf`` by extension), the safety events to ``events.csv`` and the run record to
``cycles.csv`` (:class:`~immhil.record.cycles.CyclesWriter`). The loop only enqueues frames and
events; the rows it writes into its :class:`~immhil.record.run.RunRecord` are picked up by the
writer thread from the record itself (:meth:`RunLogger.follow`). All files are flushed in
bounded intervals and closed on exit.
"""

from __future__ import annotations

import csv
import queue
import threading
import time
from pathlib import Path

import can

from immhil.gateway.safety import SafetyEvent
from immhil.record.cycles import CyclesWriter
from immhil.record.run import RunRecord
from immhil.record.schema import GATEWAY_COLUMNS

_STOP = object()


class _Follow:
    """Queue item: start (``record``) or end (``None``) writing a record's rows."""

    __slots__ = ("record",)

    def __init__(self, record: RunRecord | None) -> None:
        self.record = record


class RunLogger:
    """Frame log, ``events.csv`` and ``cycles.csv`` written by a thread; the loop only
    enqueues.

    Parameters
    ----------
    out_dir
        Directory for ``frames.<ext>``, ``cycles.csv`` and ``events.csv``.
    frame_log
        File name of the frame log; its extension picks the format (``.log`` candump,
        ``.asc``, ``.blf``).
    flush_s
        The files are flushed at least this often: a crash loses at most this interval.
    """

    def __init__(self, out_dir: Path, frame_log: str = "frames.log", flush_s: float = 0.2) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.frames_path = self.out_dir / frame_log
        self.csv_path = self.out_dir / "cycles.csv"
        self.events_path = self.out_dir / "events.csv"
        self.flush_s = flush_s
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._writer = can.Logger(str(self.frames_path))
        self._cycles = CyclesWriter(self.csv_path, GATEWAY_COLUMNS)
        self._events_file = self.events_path.open("w", newline="")
        self._events = csv.writer(self._events_file)
        self._events.writerow(["cycle", "kind", "detail"])
        self._record: RunRecord | None = None
        self._written = 0  # rows of the followed record in cycles.csv
        self.events_logged = 0
        self.frames_logged = 0
        self._thread = threading.Thread(target=self._run, name="immhil-log", daemon=True)
        self._closed = False
        self._thread.start()

    @property
    def rows_logged(self) -> int:
        """Rows written to ``cycles.csv`` so far (over every followed record)."""
        return self._cycles.rows

    def frame(self, msg: can.Message) -> None:
        """Enqueue a frame (sent or received) for the frame log."""
        self._q.put(msg)

    def event(self, ev: SafetyEvent) -> None:
        """Enqueue a safety event for ``events.csv`` (a rejected frame, a trip, a stop)."""
        self._q.put(ev)

    def follow(self, record: RunRecord | None) -> None:
        """Append the rows of ``record`` to ``cycles.csv`` as the loop writes them; None: the
        record is complete (its remaining rows are written, then it is no longer read)."""
        self._q.put(_Follow(record))

    def _rows(self) -> None:
        rec = self._record
        if rec is not None:
            n = rec.derive()
            self._cycles.write(rec.arrays(), self._written, n)
            self._written = n

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                batch = [self._q.get(timeout=self.flush_s)]
            except queue.Empty:
                batch = []
            while True:  # take what has queued up: one wake-up per batch, not per frame
                try:
                    batch.append(self._q.get_nowait())
                except queue.Empty:
                    break
            for item in batch:
                if item is _STOP:
                    self._rows()
                    self._flush()
                    return
                if isinstance(item, can.Message):
                    self._writer.on_message_received(item)
                    self.frames_logged += 1
                elif isinstance(item, SafetyEvent):
                    self._events.writerow([item.k, item.kind, item.detail])
                    self.events_logged += 1
                else:  # _Follow: finish the current record, start the next
                    self._rows()
                    self._record, self._written = item.record, 0
            self._rows()
            now = time.monotonic()
            if now - last_flush >= self.flush_s or not batch:
                self._flush()
                last_flush = now
            if batch:
                time.sleep(0.01)  # let the next batch build up (fewer GIL hand-overs)

    def _flush(self) -> None:
        self._cycles.flush()
        self._events_file.flush()
        f = getattr(self._writer, "file", None)
        if f is not None and hasattr(f, "flush"):
            f.flush()

    def close(self) -> None:
        """Write what is queued, flush and close the files (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._q.put(_STOP)
        self._thread.join(timeout=10.0)
        self._writer.stop()
        self._cycles.close()
        self._events_file.close()


__all__ = ["RunLogger"]
