"""One writer per output: an advisory lock beside each output of generate, train, reproduce.

The lock of an output ``P`` (a file or a folder) is the file ``P.lock`` beside it, held with
``fcntl.flock`` for as long as the writer runs. The kernel drops the lock when its process ends,
however it ends, so a lock left by a killed process is stale by construction: the next writer
takes it over without asking. While held, the file names its owner (pid, host, command, start
time) so that a refused second writer can say who holds the output. The file is removed when
the writer finishes; one that a kill left behind is harmless. The lock is reentrant within a
process, so a command can take it, check its output, and call the API function that takes it
again.

``flock`` locks are per host on most network filesystems: two writers on two machines that
share a folder are not kept apart (the run folder's settings check still refuses to mix runs).
"""

from __future__ import annotations

import errno
import json
import os
import socket
import sys
import time
from pathlib import Path

try:  # pragma: no cover - not on Windows
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None

__all__ = ["OutputLocked", "output_lock", "lock_path"]

#: Lock files this process holds -> how many ``with`` blocks hold each.
_HELD: dict[str, int] = {}


class OutputLocked(RuntimeError):
    """Another live process is writing the same output (or its lock file cannot be made)."""


def lock_path(out: str | Path) -> Path:
    """The lock file of output ``out``: ``out.lock`` beside it (``out`` resolved first)."""
    out = Path(out).expanduser().resolve()
    return out.with_name(out.name + ".lock")


#: errno values of a filesystem without advisory locks: the writer goes on unlocked.
_NO_LOCKS = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS)


def _owner_text(path: Path) -> str:
    try:
        owner = json.loads(path.read_text())
        return (
            f"pid {owner['pid']} on host {owner['host']} ({owner['command']}, since "
            f"{owner['started']})"
        )
    except (OSError, ValueError, KeyError, TypeError):
        return "another process (its lock file names no owner yet)"


class output_lock:  # noqa: N801 - used as a context manager, like open()
    """Hold the lock of an output for the duration of a ``with`` block.

    Args:
        out: The output (file or folder); its parent must exist or be creatable.
        arg: The option that names it (for messages), e.g. ``--out``.
        command: What writes it (for the owner record), e.g. ``ppl-ood train``.

    Raises:
        OutputLocked: If a live process holds the lock; the message names the owner.
    """

    def __init__(self, out: str | Path, arg: str = "--out", command: str | None = None) -> None:
        self.out = Path(out).expanduser().resolve()
        self.arg = arg
        self.command = command or " ".join(["ppl-ood", *sys.argv[1:3]]).strip()
        self.path = lock_path(self.out)
        self._fd: int | None = None
        self._key: str | None = None

    def __enter__(self) -> output_lock:
        if self._key is not None:
            raise RuntimeError("output_lock: this lock object is already held; make another")
        if fcntl is None:  # pragma: no cover - no advisory locks here: nothing to hold
            return self
        key = str(self.path)
        if key in _HELD:  # this process holds it already (an outer block)
            _HELD[key] += 1
            self._key = key
            return self
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = self._acquire()
        except OSError as err:
            if err.errno in _NO_LOCKS:  # pragma: no cover - a filesystem without flock
                return self
            blocker = next((a for a in self.out.parents if a.is_file()), None)
            if blocker is not None:
                raise OutputLocked(
                    f"{self.arg}: {blocker} is a file, where a folder must be; choose another "
                    f"{self.arg}"
                ) from None
            raise OutputLocked(
                f"{self.arg}: cannot create the lock file {self.path} ({err.strerror}); the "
                f"folder above {self.out} must be writable: choose another {self.arg}"
            ) from None
        try:
            owner = {
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "command": self.command,
                "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            }
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps(owner).encode())
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        self._key = key
        _HELD[key] = 1
        return self

    def _acquire(self) -> int:
        """Open and flock the lock file (retrying if it was replaced under us); its fd."""
        for _ in range(100):
            try:  # never through a link: a linked lock would truncate the file it names
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            except OSError as err:
                if err.errno != errno.ELOOP:
                    raise
                raise OutputLocked(
                    f"{self.arg}: the lock {self.path} is a symbolic link; ppl-ood does not "
                    "open locks through links (one could truncate the file it names): remove "
                    "it and run again (nothing was written)"
                ) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                os.close(fd)
                if err.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise
                raise OutputLocked(
                    f"{self.arg}: {self.out} is being written by {_owner_text(self.path)}; wait "
                    f"for it to finish, or choose another {self.arg} (nothing was written)"
                ) from None
            try:  # the holder before us may have removed the file after we opened it
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                return fd
            os.close(fd)
        raise OutputLocked(f"{self.arg}: could not lock {self.path}; try again")  # pragma: no cover

    def __exit__(self, *exc) -> None:
        if self._key is not None:
            _HELD[self._key] -= 1
            if _HELD[self._key] == 0:
                del _HELD[self._key]
            self._key = None
        if self._fd is None:
            return
        try:  # while still held, and only if the file is still ours
            if os.fstat(self._fd).st_ino == os.stat(self.path).st_ino:
                self.path.unlink()
        except OSError:
            pass
        finally:
            os.close(self._fd)  # releases the flock
            self._fd = None
