"""One writer at a time per store: an ``flock``-ed lock file beside the store.

Every command that writes a store (``ingest``, ``build``, ``windows``, and any future
repair/upgrade) runs inside ``with StoreLock(store, command, timeout):``. A second writer
waits for the lock up to ``timeout`` seconds, printing who holds it, then fails with
:class:`StoreBusyError` ("store X is being written by HOST pid PID since T (command)").

Why beside the store (``mob.zarr`` -> ``mob.zarr.lock``) and not inside it: zarr-python lists
a group by listing its directory, and any file that is not a zarr node in the root makes every
``group.members()``/``keys()``/``tree()`` of the root warn ("Object at ... is not recognized as
a component of a Zarr hierarchy"); plain-zarr readers of the store would see that.

Why ``flock``: the kernel releases the lock when its holder dies, so a SIGKILLed writer never
leaves a stale lock; the next writer gets it at once. The file holds JSON ``{host, pid,
started, command}`` for the messages only; it is removed when the holder releases the lock
(left behind by a killed holder, it is simply reused). The lock's descriptor is not
inheritable: processes started with exec (Dask workers, subprocesses) never hold it.

Where it cannot work: fsspec URLs other than ``file://`` have no lock, and file systems whose
``flock`` fails (ENOSYS, ENOLCK, EOPNOTSUPP, EINVAL: some network or FUSE file systems) are
written without one. Then :attr:`StoreLock.exclusive` is False, a warning says that
concurrent writers are not detected, and callers must not remove leftover shards (they could
be another live writer's). NFS mounted with ``nolock`` gives a lock that is only local to each
host: not detectable from here, so not guaranteed.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from mob_builder.errors import StoreBusyError, StoreWriteError

#: Seconds a second writer waits for the lock by default (``--lock-timeout``).
DEFAULT_LOCK_TIMEOUT = 600.0
LOCK_SUFFIX = ".lock"
#: ``flock`` errors that mean "this file system cannot lock", not "someone holds the lock".
_NO_FLOCK = {errno.ENOSYS, errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL}
_POLL_SECONDS = 0.1

#: Locks held by this process, by (lock file, thread): a writer that calls another writer
#: (``build`` runs ``ingest``) takes the lock once. Other threads get no free pass.
_HELD: dict[tuple[str, int], StoreLock] = {}
_HELD_GUARD = threading.Lock()


def local_store_path(store: str | Path) -> Path | None:
    """The absolute local path of a store (plain path or ``file://`` URL), None for other URLs."""
    text = str(store)
    if text.startswith("file://"):
        text = text[len("file://"):]
    elif "://" in text:
        return None
    return Path(text).expanduser().resolve()


def lock_file(store: str | Path) -> Path | None:
    """Where the writer lock of ``store`` lives: ``<store>.lock`` beside it (None for URLs)."""
    path = local_store_path(store)
    return None if path is None else path.with_name(path.name + LOCK_SUFFIX)


def _warn(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class StoreLock:
    """Exclusive writer lock of one store, held for a whole command.

    ``timeout``: seconds to wait while another writer holds it (0: refuse at once).
    ``command``: what this writer is doing, shown to writers that wait or are refused.
    ``notify``: where waiting and "no lock" messages go (default: stderr).
    After entering, :attr:`exclusive` says whether the lock really excludes other writers.
    """

    def __init__(self, store: str | Path, command: str, timeout: float = DEFAULT_LOCK_TIMEOUT,
                 notify: Callable[[str], None] = _warn) -> None:
        self.store = str(store)
        self.command = command
        self.timeout = max(0.0, float(timeout))
        self.notify = notify
        self.path = lock_file(store)
        self.exclusive = False
        self._fd: int | None = None
        self._key: tuple[str, int] | None = None
        self._nested = False

    @property
    def held(self) -> bool:
        """Whether this thread holds the lock through this object (or the one it nests in)."""
        with _HELD_GUARD:
            holder = _HELD.get(self._thread_key())
        return holder is not None and (holder is self or self._nested)

    def _thread_key(self) -> tuple[str, int]:
        return (str(self.path) if self.path is not None else self.store, threading.get_ident())

    # -- holder record ---------------------------------------------------------------------
    def holder(self) -> str:
        """'store X is being written by HOST pid PID since T (command)' from the lock file."""
        try:
            info = json.loads(self.path.read_text())
            who = f"{info['host']} pid {info['pid']} since {info['started']} ({info['command']})"
        except (OSError, ValueError, KeyError, TypeError):
            who = "another process (which has not recorded itself yet)"
        return f"store {self.store} is being written by {who}"

    def _record(self, fd: int) -> None:
        from mob_builder.store.writer import now

        data = json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "started": now(),
                           "command": self.command}).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)

    # -- acquire / release -----------------------------------------------------------------
    def _open(self) -> int:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)  # as zarr does for a new store
            return os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreWriteError.from_os_error(self.store, "its writer lock", exc) from exc

    def _unlocked(self, reason: str) -> None:
        self.exclusive = False
        self.notify(f"warning: {self.store}: {reason}; concurrent writers are not detected (run one writer at a "
                    "time) and leftover shards of interrupted runs are not removed")

    def _flock(self) -> int | None:
        """The descriptor of the locked lock file, waiting up to the timeout; None where the
        file system cannot lock."""
        deadline = time.monotonic() + self.timeout
        shown = None
        while True:
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                holder = self.holder()
                if time.monotonic() >= deadline:
                    tail = ("not waiting (--lock-timeout 0)" if self.timeout == 0
                            else f"gave up after waiting {self.timeout:g} s (--lock-timeout)")
                    raise StoreBusyError(f"{holder}; {tail}") from None
                if holder != shown:
                    self.notify(f"{holder}; waiting up to {self.timeout:g} s (--lock-timeout)")
                    shown = holder
                time.sleep(min(_POLL_SECONDS, max(0.0, deadline - time.monotonic())))
                continue
            except OSError as exc:
                os.close(fd)
                if exc.errno in _NO_FLOCK:
                    with contextlib.suppress(OSError):
                        os.unlink(self.path)
                    self._unlocked(f"its file system cannot lock {self.path} "
                                   f"(flock: {errno.errorcode.get(exc.errno, exc.errno)})")
                    return None
                raise StoreWriteError.from_os_error(self.store, "its writer lock", exc) from exc
            # The previous holder removes the file on release: if we locked a file that is no
            # longer at the path, another writer may lock the new one; start again.
            try:
                if os.path.samestat(os.fstat(fd), os.stat(self.path)):
                    return fd
            except FileNotFoundError:
                pass
            os.close(fd)

    def acquire(self) -> StoreLock:
        key = self._thread_key()
        with _HELD_GUARD:
            outer = _HELD.get(key)
        if outer is not None:  # this thread already writes this store (build -> ingest)
            self._nested, self.exclusive = True, outer.exclusive
            return self
        if self.path is None:
            self._unlocked("not a local path, so it cannot be locked")
        else:
            self._fd = self._flock()
            self.exclusive = self._fd is not None
            if self._fd is not None:
                try:
                    self._record(self._fd)
                except OSError as exc:
                    self.release()
                    raise StoreWriteError.from_os_error(self.store, "its writer lock", exc) from exc
        with _HELD_GUARD:
            _HELD[key] = self
        self._key = key
        return self

    def release(self) -> None:
        if self._key is not None:
            with _HELD_GUARD:
                _HELD.pop(self._key, None)
            self._key = None
        if self._fd is None:
            return
        try:  # remove the file while still holding the lock (waiters then re-open the path)
            if os.path.samestat(os.fstat(self._fd), os.stat(self.path)):
                os.unlink(self.path)
        except OSError:
            pass  # a read-only or full disk must not hide the run's own outcome
        os.close(self._fd)  # releases the flock
        self._fd = None

    def __enter__(self) -> StoreLock:
        return self.acquire()

    def __exit__(self, *exc_info) -> None:
        if not self._nested:
            self.release()
