"""The worker process: how the module starts it and reads what it reports.

The Slicer module runs long work (particle extraction, registration) in a separate ``PythonSlicer`` process, so the
GUI stays responsive and Cancel can stop it: ``PythonSlicer Scripts/worker.py COMMAND ARGS`` runs
``robotslicer --log-json COMMAND ARGS``. The worker writes one JSON object per line on stderr::

    {"time": 1765750000.1, "level": "INFO", "logger": "robotslicer", "message": "...", "event": "log"}
    {"event": "stage", "stage": "matching", "status": "start" | "end", "seconds": 1.2 (at end), ...}
    {"event": "progress", "stage": "matching", "fraction": 0.4, ...}
    {"event": "error", "exit_code": 2, "message": "--moving: no such file: ...", ...}

and the command's summary JSON on stdout. Exit code 0: done; 2: bad input; 1: internal error. Cancel terminates the
process (the worker then removes its temporary files) and kills it if it does not stop; the library writes every
output under a temporary name and renames it, so a cancelled run leaves no partial file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

#: The worker script, beside this package in the module folder (``RobotSlicer/Scripts/worker.py``).
WORKER_SCRIPT = Path(__file__).resolve().parents[1] / "Scripts" / "worker.py"

EVENTS = ("log", "stage", "progress", "error")


def worker_command(python: str, arguments: list[str]) -> list[str]:
    """The worker's command line: ``python`` (``PythonSlicer`` inside Slicer), the script, the ``robotslicer``
    arguments (a command and its options, as :mod:`.parameters` builds them)."""
    if not arguments:
        raise ValueError("arguments: expected a robotslicer command (register, extract, ...) and its options")
    return [str(python), str(WORKER_SCRIPT), *map(str, arguments)]


@dataclass(frozen=True)
class WorkerEvent:
    """One line of the worker's stderr. ``event`` is one of :data:`EVENTS`, or ``"text"`` for a line that is not a
    JSON event (a library printing directly to stderr)."""

    event: str
    message: str = ""
    level: str = "INFO"
    stage: str | None = None
    status: str | None = None
    fraction: float | None = None
    seconds: float | None = None
    exit_code: int | None = None


def parse_worker_line(line: str | bytes) -> WorkerEvent | None:
    """The event a stderr line reports; None for a blank line. A malformed fraction is clipped into [0, 1]."""
    text = line.decode("utf-8", "replace") if isinstance(line, bytes) else line
    text = text.strip()
    if not text:
        return None
    try:
        record = json.loads(text)
    except ValueError:
        record = None
    if not isinstance(record, dict) or record.get("event") not in EVENTS:
        return WorkerEvent("text", message=text, level="WARNING")
    fraction = record.get("fraction")
    if isinstance(fraction, int | float):
        fraction = min(max(float(fraction), 0.0), 1.0)
    else:
        fraction = None
    seconds = record.get("seconds")
    exit_code = record.get("exit_code")
    return WorkerEvent(record["event"], message=str(record.get("message", "")), level=str(record.get("level", "INFO")),
                       stage=record.get("stage"), status=record.get("status"), fraction=fraction,
                       seconds=float(seconds) if isinstance(seconds, int | float) else None,
                       exit_code=int(exit_code) if isinstance(exit_code, int) else None)


@dataclass
class WorkerProgress:
    """What the GUI shows of a running worker: the current stage, its completed fraction, the log, the error.

    Feed it stderr text as it arrives (:meth:`feed` keeps an incomplete last line until its end arrives).
    """

    stage: str = ""
    fraction: float = 0.0
    log: list[str] = field(default_factory=list)
    error: str | None = None
    stage_seconds: dict[str, float] = field(default_factory=dict)
    _pending: str = ""

    def feed(self, chunk: str | bytes) -> list[WorkerEvent]:
        """Consume a chunk of stderr; return the events of its complete lines, in order."""
        text = chunk.decode("utf-8", "replace") if isinstance(chunk, bytes) else chunk
        *lines, self._pending = (self._pending + text).split("\n")
        events = [e for e in map(parse_worker_line, lines) if e is not None]
        for e in events:
            self._apply(e)
        return events

    def finish(self) -> list[WorkerEvent]:
        """Consume the last line if the stream ended without a newline."""
        return self.feed("\n") if self._pending else []

    def _apply(self, e: WorkerEvent) -> None:
        if e.event == "stage" and e.stage:
            if e.status == "start":
                self.stage, self.fraction = e.stage, 0.0
            elif e.status == "end":
                self.fraction = 1.0
                if e.seconds is not None:
                    self.stage_seconds[e.stage] = e.seconds
            self.log.append(f"{e.stage}: {e.status}" + (f" ({e.seconds:.1f} s)" if e.seconds is not None else ""))
        elif e.event == "progress":
            self.stage = e.stage or self.stage
            self.fraction = e.fraction if e.fraction is not None else self.fraction
        elif e.event == "error":
            self.error = e.message
            self.log.append(f"error: {e.message}")
        else:
            self.log.append(e.message)

    @property
    def status(self) -> str:
        """One status line: the error, else the current stage with its percentage."""
        if self.error:
            return f"Error: {self.error}"
        return f"{self.stage}: {100 * self.fraction:.0f} %" if self.stage else ""


def parse_summary(stdout: str | bytes) -> dict:
    """The summary JSON object the command prints on stdout (ValueError naming the worker when it is not one)."""
    text = stdout.decode("utf-8", "replace") if isinstance(stdout, bytes) else stdout
    try:
        summary = json.loads(text)
    except ValueError:
        raise ValueError(f"worker: stdout is not the summary JSON: {text.strip()[:200]!r}") from None
    if not isinstance(summary, dict):
        raise ValueError(f"worker: expected a JSON object on stdout, got {type(summary).__name__}")
    return summary
