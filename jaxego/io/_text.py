"""Opening plain, gzip and bzip2 text files by their suffix."""

import bz2
import gzip
from pathlib import Path


def open_text(path: str | Path, mode: str = "rt"):
    """Open a text file; `.gz` and `.bz2` are decompressed (or compressed, for writing)."""
    path = Path(path)
    if path.suffix == ".gz":
        return gzip.open(path, mode, encoding="utf-8", errors="replace")
    if path.suffix == ".bz2":
        return bz2.open(path, mode, encoding="utf-8", errors="replace")
    return open(path, mode.replace("t", ""), encoding="utf-8", errors="replace")


class ParseError(ValueError):
    """A malformed line of a data file (names the file, the line number and the line)."""

    def __init__(self, path, line_number: int, line: str, reason: str):
        shown = line.strip()
        shown = shown if len(shown) <= 120 else shown[:117] + "..."
        super().__init__(f"{path}:{line_number}: {reason}: {shown!r}")
        self.path, self.line_number, self.reason = path, line_number, reason
