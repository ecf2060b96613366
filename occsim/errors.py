"""Errors that speak to the user: which file, which record, what to do."""

from __future__ import annotations


class OccsimError(Exception):
    """A problem with the user's input or arguments, reported without a traceback."""


class RecordError(OccsimError):
    """A record that cannot be read, named by file and record index."""

    def __init__(self, path: str, index: int, reason: str):
        self.path = str(path)
        self.index = index
        self.reason = reason
        super().__init__(f"{self.path}, record {index}: {reason}")
