"""Atomic file writes: a file appears under its name only once complete, and never mixed;
and whole-line appends for the per-episode store (`append_line`).

Every writer in the package goes through `atomic_path` (for libraries that write to a path:
h5py, safetensors, matplotlib, OpenCV, video encoders) or `atomic_write_text` /
`atomic_write_bytes`. The temporary file gets a unique name in the destination folder (so
`os.replace` is a rename on one file system, and two writers never share a temporary), is
flushed and fsynced before the rename, and is removed if the write fails or is interrupted.
The rename itself is atomic: readers see the old file or the new one, never a half file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _fsync_file(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # some file systems do not open folders; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a unique temporary path beside `path`; on success it replaces `path`.

    The temporary keeps `path`'s suffix (libraries pick formats from it) and is created with
    the permissions a plain file would get (mkstemp's are 0600). On an exception, including
    KeyboardInterrupt, the temporary is removed and `path` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=path.suffix, dir=path.parent, prefix=f".{path.stem}.")
    os.close(fd)
    try:
        yield Path(tmp)
        # After the write: some libraries (safetensors) recreate the file, undoing an earlier chmod.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        _fsync_file(tmp)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", newline: str | None = None) -> Iterator:
    """open() for writing whose result appears at `path` only when the block completes."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes whole files: mode must be 'w' or 'wb', got {mode!r}")
    with atomic_path(path) as tmp:
        kwargs = {} if mode == "wb" else {"encoding": "utf-8", "newline": newline}
        with open(tmp, mode, **kwargs) as fh:
            yield fh


def append_line(path: str | Path, line: str) -> None:
    """Append one line to a log-like file (the per-episode store): a single O_APPEND write of the
    whole line, fsynced, so concurrent appenders never interleave within a line on a local file
    system, and a crash can tear only the last line (its reader detects that: no newline)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = (line.rstrip("\n") + "\n").encode("utf-8")
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
    try:
        written = os.write(fd, data)
        if written != len(data):  # a full disk: leave a torn line the reader drops, and say so
            raise OSError(f"{path}: short write ({written} of {len(data)} bytes)")
        os.fsync(fd)
    finally:
        os.close(fd)
