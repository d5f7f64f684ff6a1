"""The bag writer's crash-safe output stream, and how the OS errors that stop it read.

Every write goes straight to the OS and the file always ends in a valid provisional footer (a
SIGKILL between two writes leaves a complete MCAP file); the OS errors that stop a recording
are described in one line.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Sequence
from pathlib import Path

from deepforge_ros.io.bag.format import _PROVISIONAL_TAIL


class ProvisionalFooterFile:
    """The output stream of the mcap ``Writer``, a complete MCAP file after every write.

    Every write goes straight to the OS with one ``pwritev`` at the logical end of the file,
    followed by a provisional DataEnd + Footer + magic that the next write overwrites; ``tell``
    gives the logical end (without the tail), so the offsets the Writer puts into its indexes
    are right. A SIGKILL between two writes therefore leaves a complete (summary-less) MCAP
    file.
    """

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.position = 0
        self.writes = 0
        self.provisional = True

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Append ``data`` at the logical end, with the provisional tail after it.

        Returns:
            The number of bytes of ``data`` written (all of them).

        Raises:
            OSError: as ``write_at``; nothing is advanced.
        """
        size = len(data)
        if size == 0:
            return 0
        buffers = [bytes(data) if isinstance(data, memoryview) else data]
        if self.provisional:
            buffers.append(_PROVISIONAL_TAIL)
        total = size + (len(_PROVISIONAL_TAIL) if self.provisional else 0)
        self.write_at(self.position, buffers, total)
        self.position += size
        self.writes += 1
        return size

    def write_at(self, offset: int, buffers: Sequence[bytes | bytearray], total: int) -> None:
        """Write all of ``buffers`` (``total`` bytes) at ``offset``, with one ``pwritev``.

        A short write is finished byte by byte.

        Raises:
            OSError: ENOSPC, EDQUOT, EIO; it propagates with nothing advanced.
        """
        written = os.pwritev(self._fd, buffers, offset)
        if written < total:  # a short write (signal, full disk): finish it byte-exactly
            rest = b"".join(bytes(b) for b in buffers)[written:]
            offset += written
            while rest:
                count = os.pwrite(self._fd, rest, offset)
                if count <= 0:
                    raise OSError(errno.EIO, "could not write to the bag file")
                rest, offset = rest[count:], offset + count

    def tell(self) -> int:
        """The logical end of the file (without the provisional tail)."""
        return self.position

    def flush(self) -> None:
        """Nothing to do: every write already went to the OS (which a SIGKILL does not undo)."""

    def cut(self) -> None:
        """Drop everything after the logical end (a half-written record, the provisional tail).

        This frees their space, which never fails on a full disk.
        """
        os.ftruncate(self._fd, self.position)

    def close(self) -> None:
        """Cut any provisional tail after the real end, make the file durable, close it."""
        os.ftruncate(self._fd, self.position)
        os.fsync(self._fd)
        self.close_descriptor()

    def fileno(self) -> int:
        """The file descriptor (-1 once closed)."""
        return self._fd

    def close_descriptor(self) -> None:
        """Close the file descriptor (once)."""
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)


def describe_os_error(error: OSError) -> str:
    """One line for an OS error: its message and errno name.

    For example "No space left on device (ENOSPC)".
    """
    name = errno.errorcode.get(error.errno or 0, "")
    return f"{error.strerror or error}{f' ({name})' if name else ''}"
