"""What the tools print on a terminal: one lock for every thread's lines, the stages' log lines
filtered by level and coloured on a TTY (NO_COLOR honoured), and every tool's --version."""

from __future__ import annotations

import argparse
import os
import re
import sys
import threading
from importlib import metadata

LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
# A stage's log line (stages/base.py): time, stage name, level, message.
_LOG_LINE = re.compile(r"^\d\d:\d\d:\d\d\.\d{3} \S+\s+(DEBUG|INFO|WARNING|ERROR|CRITICAL) ")
_COLOURS = {"WARNING": "33", "ERROR": "31", "CRITICAL": "31", "warning:": "33", "error:": "31"}
_LAUNCH_LEVEL = re.compile(r"^\[launch\] (warning:|error:)")

_lock = threading.Lock()


def version() -> str:
    try:
        return metadata.version("harvestnet")
    except metadata.PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown"


def add_version(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--version", action="version", version=f"%(prog)s {version()}")


def colour_wanted(stream=sys.stdout) -> bool:
    """Colour on a terminal, unless NO_COLOR is set (no-color.org) or TERM is dumb."""
    return stream.isatty() and not os.environ.get("NO_COLOR") and os.environ.get("TERM") != "dumb"


def level_of(line: str) -> str | None:
    """A stage log line's level; None for anything else (a traceback's lines, a tool's)."""
    m = _LOG_LINE.match(line)
    return m.group(1) if m else None


def shown(line: str, quiet: bool) -> bool:
    """--quiet keeps a stage's warnings and errors and whatever is not a log line (a traceback)."""
    return not quiet or level_of(line) not in ("DEBUG", "INFO")


def coloured(line: str) -> str:
    level = level_of(line)
    if level is None and (m := _LAUNCH_LEVEL.match(line)):
        level = m.group(1)
    if level not in _COLOURS:
        return line
    return f"\033[{_COLOURS[level]}m{line}\033[0m"


class Console:
    """The launcher's terminal: every line through one lock, stage lines by --quiet, colour on a TTY."""

    def __init__(self, quiet: bool = False, colour: bool | None = None):
        self.quiet = quiet
        self.colour = colour_wanted() if colour is None else colour

    def say(self, *lines: str) -> None:
        with _lock:
            for line in lines:
                print(coloured(line) if self.colour else line, flush=True)

    def stage_line(self, line: str) -> None:
        if shown(line, self.quiet):
            self.say(line)
