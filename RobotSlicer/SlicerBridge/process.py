"""The worker process: how the module starts it and reads what it reports.

The Slicer module runs long work (particle extraction, registration) in a separate ``PythonSlicer`` process, so the
GUI stays responsive and Cancel can stop it: ``PythonSlicer Scripts/worker.py COMMAND ARGS`` runs
``robotslicer --log-json COMMAND ARGS``. The worker writes one JSON object per line on stderr::

    {"time": 1765750000.1, "level": "INFO", "logger": "robotslicer", "message": "...", "event": "log"}
    {"event": "stage", "stage": "matching", "status": "start" | "end", "seconds": 1.2 (at end), ...}
    {"event": "progress", "stage": "matching", "fraction": 0.4, ...}
    {"event": "error", "exit_code": 2, "message": "--moving: no such file: ...", ...}

and the command's summary JSON on stdout. Exit code 0: done; 2: bad input; 1: internal error. The library writes
every output under a temporary name and renames it, so a cancelled run leaves no partial file.

**Cancel** (:func:`terminate_tree`). Inside Slicer ``PythonSlicer`` is CTK's application launcher: it sets the
environment up and runs the real interpreter (``python-real``) as its *child*, forwarding no signal, so the process
the module started is not the worker. Cancel therefore ends the whole tree: SIGTERM to the launcher's descendants (the
worker unwinds, removes the files it was writing and exits with 143; the launcher then exits with that code), SIGKILL
to what is left after a grace period, the launcher last. On Windows console programs ignore ``terminate()``:
``taskkill /T /F`` ends the tree there (no cleanup runs in the worker; the module deletes its scratch folder).

Like :mod:`.parameters`, this module needs only the standard library and runs on the Python of every Slicer the
module may be loaded into (3.9 in Slicer 5.6 and 5.8), so the module can say which Slicer it needs.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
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
    if isinstance(fraction, (int, float)):
        fraction = min(max(float(fraction), 0.0), 1.0)
    else:
        fraction = None
    seconds = record.get("seconds")
    exit_code = record.get("exit_code")
    return WorkerEvent(record["event"], message=str(record.get("message", "")), level=str(record.get("level", "INFO")),
                       stage=record.get("stage"), status=record.get("status"), fraction=fraction,
                       seconds=float(seconds) if isinstance(seconds, (int, float)) else None,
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


# ------------------------------------------------------------------------------------------- cancel
def child_processes(pid: int) -> list[int]:
    """The descendants of process ``pid`` (children before grandchildren); POSIX: ``/proc`` or ``ps``."""
    parents: dict[int, int] = {}
    if os.path.isdir("/proc/self"):
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    with open(f"/proc/{entry}/stat", "rb") as stat:
                        fields = stat.read().rpartition(b")")[2].split()  # after "pid (name)": state, ppid, ...
                except OSError:  # ended meanwhile
                    continue
                parents[int(entry)] = int(fields[1])
    else:
        listing = subprocess.run(["ps", "-A", "-o", "pid=", "-o", "ppid="], capture_output=True, text=True,
                                 check=True).stdout
        for line in listing.splitlines():
            child, parent = line.split()
            parents[int(child)] = int(parent)
    found, frontier = [], [pid]
    while frontier:
        frontier = [child for child, parent in parents.items() if parent in frontier and child not in found]
        found += frontier
    return found


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (a zombie, ended but not yet reaped by its parent, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    if os.path.isdir("/proc/self"):
        try:
            with open(f"/proc/{pid}/stat", "rb") as stat:
                return stat.read().rpartition(b")")[2].split()[0] != b"Z"
        except OSError:
            return False
    state = subprocess.run(["ps", "-o", "stat=", "-p", str(pid)], capture_output=True, text=True).stdout.strip()
    return bool(state) and not state.startswith("Z")


def terminate_tree(pid: int, grace_s: float = 3.0) -> None:
    """End process ``pid`` and all its descendants: the launcher ``PythonSlicer`` and the worker it runs.

    POSIX: SIGTERM to the descendants (the worker's cleanup runs), SIGKILL to those still running after ``grace_s``
    seconds; then ``pid`` itself is given ``grace_s`` to exit by itself (a launcher does once its child has, with the
    child's exit code) before SIGTERM and SIGKILL. Without descendants ``pid`` is the worker: SIGTERM at once.
    Windows: ``taskkill /T /F`` (console programs ignore a polite request)."""
    if sys.platform == "win32":
        subprocess.run(["taskkill", "/PID", str(pid), "/T", "/F"], capture_output=True, check=False)
        return
    children = child_processes(pid)
    for group, signals in ((children, (signal.SIGTERM, signal.SIGKILL)),
                           ([pid], (None, signal.SIGTERM, signal.SIGKILL) if children else
                            (signal.SIGTERM, signal.SIGKILL))):
        for sig in signals:
            group = [p for p in group if process_alive(p)]
            for p in group if sig is not None else []:
                try:
                    os.kill(p, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + grace_s
            while group and time.monotonic() < deadline:
                time.sleep(0.05)
                group = [p for p in group if process_alive(p)]
            if not group:
                break
