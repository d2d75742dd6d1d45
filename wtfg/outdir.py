"""Output folders that lose nothing: one writer at a time, files replaced whole.

Every ``wtfg`` command that writes into a folder first :func:`claim` s it: an exclusive
``fcntl`` lock on ``FOLDER/.wtfg.lock``, held while the command runs and released by the
operating system when the process ends however it ends (so a killed run leaves no stale
lock). A second command on the same folder is refused with a message naming the first.

:func:`write_json` and :func:`write_text` replace a file whole (temporary file, ``fsync``,
rename): a reader, or a run interrupted mid-write, sees the old file or the new one.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path

LOCK = ".wtfg.lock"


class FolderBusy(RuntimeError):
    """Another process holds the output folder (:func:`claim`)."""


def prepare(out: str | os.PathLike) -> Path:
    """``out`` as a folder that exists and is writable, or a clear error naming it and the fix."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} is a file, not a folder: pass a folder (it is created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OSError(f"cannot create the output folder {out} ({err.strerror or err}): pass an --out you can "
                      "write to") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise PermissionError(f"the output folder {out} is not writable: pass an --out you can write to")
    return out


@contextmanager
def claim(out: str | os.PathLike, command: str = "wtfg"):
    """Hold ``out`` (created if missing) for this process while the block runs; yields the folder.

    Raises :class:`FolderBusy` when another process holds it.
    """
    import fcntl

    out = prepare(out)
    fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 512, 0).decode(errors="replace").strip() or "another process"
            raise FolderBusy(f"{out} is in use by {holder}: wait for it to finish, or pass another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"`{command}` (pid {os.getpid()})".encode(), 0)
        yield out
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Replace ``path`` with ``text`` atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def write_json(path: str | os.PathLike, value, **kwargs) -> Path:
    """Replace ``path`` with ``value`` as indented JSON atomically (``kwargs`` go to ``json.dumps``)."""
    return write_text(path, json.dumps(value, indent=2, **kwargs))
