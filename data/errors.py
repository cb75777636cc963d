"""The one error a dataset problem raises: a ValueError naming the file and the problem."""

from __future__ import annotations

from pathlib import Path


class DatasetError(ValueError):
    """A dataset file is missing, unreadable or breaks the schema.

    `str(error)` is `"<file>: <problem>"`, ready for a one-line CLI message; `file` and `problem`
    are kept apart for callers that want them separately.
    """

    def __init__(self, file: Path | str, problem: str) -> None:
        self.file = Path(file)
        self.problem = problem
        super().__init__(f"{self.file}: {problem}")

    def __reduce__(self) -> tuple:
        # Ray and multiprocessing pickle exceptions; rebuild from the two parts, not from str().
        return (type(self), (self.file, self.problem))
