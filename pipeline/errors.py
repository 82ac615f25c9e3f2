"""One exception hierarchy for the whole pipeline.

Every error says *what* is wrong and, where there is one, *which file*: an operator reading the
message must know what to fix without opening the code.
"""
from __future__ import annotations

from pathlib import Path


class HRT1Error(Exception):
    """Base class of every error the project raises on purpose."""


class InputError(HRT1Error, ValueError):
    """A value handed to a public function has the wrong shape, unit or content."""


class DemoFormatError(HRT1Error):
    """A demo folder (or a file in it) does not follow the demo layout (DESIGN.md §4).

    ``path`` is the offending file or folder; the message always starts with it.
    """

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class RobotModelError(HRT1Error):
    """The robot model cannot be built or a joint/frame name is unknown."""


class NoSolutionFound(HRT1Error):
    """A solver did not produce a usable answer; ``status`` keeps the solver's own word."""

    def __init__(self, message: str, status: str = "", details: dict | None = None):
        self.status = status
        self.details = details or {}
        super().__init__(message if not status else f"{message} (solver status: {status})")
