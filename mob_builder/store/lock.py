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

Object storage (``s3://``): there is no ``flock``, so the lock is an object beside the store
(``s3://bucket/mob.zarr.lock``) created with a conditional write (``If-None-Match: *``: exactly one
of two writers creating it at once succeeds) and held as a *lease*: its holder rewrites it every
third of :data:`LEASE_SECONDS` (``MOB_LOCK_LEASE_SECONDS`` in the environment), and a lock not
rewritten for a whole lease is stale (its holder died) and is taken over. ``memory://`` stores
live in one process and are locked like this too. Taking over a stale lease is not atomic
(two writers taking over the same stale lease at once can both succeed), and the writers'
clocks must agree to well within a lease.

Where it cannot work: fsspec URLs of protocols without conditional writes (anything but
``s3``, ``memory`` and local paths) have no lock, and file systems whose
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
from mob_builder.store.location import is_url, store_location, url_protocol

#: Seconds a second writer waits for the lock by default (``--lock-timeout``).
DEFAULT_LOCK_TIMEOUT = 600.0
#: Seconds an object-storage lock stays valid without being rewritten by its holder (a killed
#: holder blocks the next writer this long). ``MOB_LOCK_LEASE_SECONDS`` overrides it.
LEASE_SECONDS = 60.0
#: URL protocols whose file systems create an object only if it does not exist, atomically.
CONDITIONAL_CREATE = ("s3", "s3a", "memory")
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
    location = store_location(store)
    return None if is_url(location) else Path(location)


def lease_seconds() -> float:
    """:data:`LEASE_SECONDS`, or ``MOB_LOCK_LEASE_SECONDS`` from the environment."""
    try:
        return max(0.5, float(os.environ.get("MOB_LOCK_LEASE_SECONDS", LEASE_SECONDS)))
    except ValueError:
        return LEASE_SECONDS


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
                 notify: Callable[[str], None] = _warn, storage_options: dict | None = None) -> None:
        self.store = str(store)
        self.location = store_location(store)
        self.command = command
        self.timeout = max(0.0, float(timeout))
        self.notify = notify
        self.path = lock_file(self.location)
        self.exclusive = False
        self._fd: int | None = None
        self._key: tuple[str, int] | None = None
        self._nested = False
        self._lease: _Lease | None = None
        self._storage_options = storage_options

    @property
    def held(self) -> bool:
        """Whether this thread holds the lock through this object (or the one it nests in)."""
        with _HELD_GUARD:
            holder = _HELD.get(self._thread_key())
        return holder is not None and (holder is self or self._nested)

    def _thread_key(self) -> tuple[str, int]:
        return (str(self.path) if self.path is not None else self.location, threading.get_ident())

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
        if self.path is None and url_protocol(self.location) in CONDITIONAL_CREATE:
            self._lease = _Lease(self)
            self._lease.acquire()
            self.exclusive = True
        elif self.path is None:
            self._unlocked(f"{url_protocol(self.location)}:// has no conditional writes here, so the store cannot "
                           "be locked")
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
        if self._lease is not None:
            self._lease.release()
            self._lease = None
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


class _Lease:
    """The object-storage lock of a :class:`StoreLock` (see the module): an object created only if
    absent, rewritten by a daemon thread while held, deleted on release if it is still ours."""

    def __init__(self, lock: StoreLock) -> None:
        import fsspec

        self.lock = lock
        self.url = lock.location + LOCK_SUFFIX
        self.fs, self.key = fsspec.core.url_to_fs(self.url, **(lock._storage_options or {}))
        self.token = f"{socket.gethostname()}:{os.getpid()}:{threading.get_ident()}:{time.time_ns()}"
        self.lease = lease_seconds()
        from mob_builder.store.writer import now

        self.started = now()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _record(self) -> bytes:
        return json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "started": self.started,
                           "command": self.lock.command, "token": self.token, "lease_s": self.lease,
                           "renewed": time.time()}).encode()

    def read(self) -> dict | None:
        """The lock object's record; None when there is none; {} when it does not parse."""
        try:
            data = self.fs.cat_file(self.key)
        except FileNotFoundError:
            return None
        try:
            info = json.loads(data)
            return info if isinstance(info, dict) else {}
        except ValueError:
            return {}

    def holder(self, info: dict | None) -> str:
        try:
            who = f"{info['host']} pid {info['pid']} since {info['started']} ({info['command']})"
        except (KeyError, TypeError):
            who = "another process (which has not recorded itself yet)"
        return f"store {self.lock.store} is being written by {who}"

    def _create(self) -> bool:
        try:
            self.fs.pipe_file(self.key, self._record(), mode="create")
            return True
        except FileExistsError:
            return False
        except OSError as exc:
            if "precondition" in str(exc).lower() or "412" in str(exc):
                return False
            raise StoreWriteError.from_os_error(self.lock.store, "its writer lock", exc) from exc

    def acquire(self) -> None:
        deadline = time.monotonic() + self.lock.timeout
        shown = None
        while not self._create():
            info = self.read()
            if info is not None:
                age = time.time() - float(info.get("renewed", 0) or 0)
                if age > float(info.get("lease_s", LEASE_SECONDS) or LEASE_SECONDS):
                    self.lock.notify(f"{self.holder(info)}, but that lock was last renewed {age:.0f} s ago "
                                     "(its writer died): taking it over")
                    with contextlib.suppress(FileNotFoundError):
                        self.fs.rm_file(self.key)
                    continue
            holder = self.holder(info)
            if time.monotonic() >= deadline:
                tail = ("not waiting (--lock-timeout 0)" if self.lock.timeout == 0
                        else f"gave up after waiting {self.lock.timeout:g} s (--lock-timeout)")
                raise StoreBusyError(f"{holder}; {tail}")
            if holder != shown:
                self.lock.notify(f"{holder}; waiting up to {self.lock.timeout:g} s (--lock-timeout)")
                shown = holder
            time.sleep(min(_POLL_SECONDS * 5, max(0.0, deadline - time.monotonic())))
        self._thread = threading.Thread(target=self._renew, name="mob-lock-lease", daemon=True)
        self._thread.start()

    def _renew(self) -> None:
        while not self._stop.wait(self.lease / 3):
            with contextlib.suppress(Exception):  # a missed renewal is retried; the lease has margin
                self.fs.pipe_file(self.key, self._record())

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with contextlib.suppress(Exception):  # never hide the run's own outcome
            if (self.read() or {}).get("token") == self.token:
                self.fs.rm_file(self.key)
