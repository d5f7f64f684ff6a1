"""The bag's exceptions.

What callers catch, and the internal marker of a record that does not hold what it declares.
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

import zstandard
from mcap.exceptions import McapError

if TYPE_CHECKING:
    from deepforge_ros.io.bag.summary import BagSummary


class BagError(Exception):
    """A bag that cannot be written or read (missing, not MCAP, corrupt, misused writer)."""


class BagWriteError(BagError):
    """The bag could not be written further (a full disk, an I/O error).

    The writer has sealed what was on disk (a summary that counts only that, marked incomplete
    with the reason) and is closed; ``summary`` is the bag as read back (None if it could not
    be).
    """

    def __init__(self, message: str, summary: BagSummary | None) -> None:
        super().__init__(message)
        self.summary = summary


_CORRUPT = (McapError, ValueError, struct.error, zstandard.ZstdError, RuntimeError, EOFError,
            UnicodeDecodeError, IndexError, KeyError)


class _CorruptError(Exception):
    """A record that does not hold what it declares (internal: becomes a BagError/problem)."""
