"""The errors a dataset problem raises: ValueErrors naming the file and the problem."""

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


class ShardChecksumError(DatasetError):
    """A shard's bytes differ from the sha256 its manifest recorded: it changed after collection
    (edited, truncated, a disk fault). Raised before h5py sees the file, whose reaction to
    damaged metadata ranges from a deep traceback to a hang."""

    def __init__(self, file: Path | str, problem: str = "") -> None:
        super().__init__(
            file,
            problem
            or "sha256 mismatch with manifest.json (changed after collection or corrupt); "
            "`didrive collect ... --resume` recollects it",
        )
