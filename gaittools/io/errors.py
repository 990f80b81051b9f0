"""The one exception type of the readers and the ingestion: bad input, named by file."""

from __future__ import annotations

from pathlib import Path


class DataFormatError(ValueError):
    """A raw input file does not match docs/formats.md.

    The message always starts with the offending file (or folder) and says what was expected and
    what was found, e.g. ``data/raw/exo/S01/NA_T2.csv: line 312: time goes backwards ...``.

    Attributes
    ----------
    path:
        The file or folder at fault.
    problem:
        What was wrong, without the path.
    """

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
