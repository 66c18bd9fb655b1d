"""Progress and logging of long jobs: tqdm bars for people, JSON lines for programs (the Slicer module, clusters).

A job is a sequence of named, timed **stages** (``extract moving``, ``registration``, ``transfer`` ...). A
:class:`Reporter` shows each stage as a tqdm bar on stderr (off with ``--quiet`` or ``--log-json``, and when stderr is
not a terminal), logs its start and end, adds its duration to ``timings_s``, and turns the library's progress messages
(the ``progress`` callbacks of :func:`~RobotSlicer.Logic.registration.pipeline.register` and
:func:`~RobotSlicer.Logic.particles.extract_particles`) into log records.

``robotslicer --log-json`` writes one JSON object per line on stderr, the protocol of the Slicer worker process:

- every record: ``time`` (unix s), ``level``, ``logger``, ``message``, ``event``;
- ``event: "log"``: a plain log record;
- ``event: "stage"``: ``stage`` (name), ``status`` (``"start"`` or ``"end"``), ``seconds`` (at the end);
- ``event: "progress"``: ``stage``, ``fraction`` in [0, 1];
- ``event: "error"``: ``exit_code`` (2 bad input, 1 internal error), ``message``, ``traceback`` for internal errors.

The command's result (a JSON summary) is printed on stdout.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from tqdm import tqdm

LOGGER = logging.getLogger("robotslicer")
#: The library's module loggers (``RobotSlicer.Logic.ot.matching`` ...), routed like :data:`LOGGER`.
LIBRARY_LOGGER = logging.getLogger("RobotSlicer")
#: Extra fields a log record may carry into its JSON line.
JSON_FIELDS = ("event", "stage", "status", "seconds", "fraction", "exit_code", "traceback")


class JsonLinesFormatter(logging.Formatter):
    """One JSON object per record (fields in the module docstring)."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {"time": round(record.created, 3), "level": record.levelname, "logger": record.name,
                 "message": record.getMessage(), "event": "log"}
        entry.update({key: getattr(record, key) for key in JSON_FIELDS if hasattr(record, key)})
        if record.exc_info and "traceback" not in entry:
            entry["traceback"] = self.formatException(record.exc_info)
        return json.dumps(entry)


@contextmanager
def logging_to_stderr(*, verbose: bool = False, quiet: bool = False, log_json: bool = False) -> Iterator[None]:
    """While the block runs, route the ``robotslicer`` and library loggers to stderr: JSON lines (level INFO) with
    ``log_json``, else plain text at INFO (``verbose``), WARNING (default) or ERROR (``quiet``). The loggers'
    previous handlers and levels come back afterwards (the command can run inside another program)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLinesFormatter() if log_json else logging.Formatter("%(name)s: %(message)s"))
    level = logging.INFO if (verbose or log_json) else logging.ERROR if quiet else logging.WARNING
    saved = [(logger, logger.level, logger.propagate) for logger in (LOGGER, LIBRARY_LOGGER)]
    if log_json or quiet:  # KeOps prints its own notices (read when pykeops is first imported)
        os.environ.setdefault("KEOPS_VERBOSE", "0")
    for logger, _, _ in saved:
        logger.addHandler(handler)
        logger.setLevel(level)
        logger.propagate = False
    try:
        yield
    finally:
        for logger, old_level, old_propagate in saved:
            logger.removeHandler(handler)
            logger.setLevel(old_level)
            logger.propagate = old_propagate


@dataclass
class Stage:
    """A running stage: ``message`` logs a progress message, ``advance`` moves the bar by ``steps`` of ``total``."""

    name: str
    bar: tqdm
    logger: logging.Logger
    total: int | None

    def message(self, text: str) -> None:
        self.logger.info(f"{self.name}: {text}", extra={"stage": self.name})
        self.bar.set_postfix_str(text, refresh=True)

    def advance(self, steps: int = 1) -> None:
        self.bar.update(steps)
        if self.total:
            self.logger.info(f"{self.name}: {self.bar.n}/{self.total}",
                             extra={"event": "progress", "stage": self.name,
                                    "fraction": round(min(1.0, self.bar.n / self.total), 4)})


@dataclass
class Reporter:
    """Where a job reports its stages. ``bars``: show tqdm bars (tqdm leaves them out when stderr is not a
    terminal); ``timings_s``: seconds spent in each stage, summed over repeated stages."""

    bars: bool = True
    logger: logging.Logger = LOGGER
    timings_s: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[Stage]:
        """Time the enclosed block as stage ``name`` (``total``: its number of steps, when known)."""
        self.logger.info(f"{name}: start", extra={"event": "stage", "stage": name, "status": "start"})
        start = time.perf_counter()
        bar = tqdm(total=total, desc=name, disable=None if self.bars else True, leave=False, file=sys.stderr,
                   dynamic_ncols=True)
        try:
            yield Stage(name, bar, self.logger, total)
        finally:
            bar.close()
            seconds = time.perf_counter() - start
            self.timings_s[name] = round(self.timings_s.get(name, 0.0) + seconds, 3)
            self.logger.info(f"{name}: done in {seconds:.1f} s",
                             extra={"event": "stage", "stage": name, "status": "end", "seconds": round(seconds, 3)})
