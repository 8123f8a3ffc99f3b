"""One error hierarchy for the builder. Every message names the file, shard or key at fault."""

from __future__ import annotations


class MobError(Exception):
    """Base class of every error MOB raises on purpose."""


class SourceError(MobError, ValueError):
    """A source motion file cannot be turned into a sequence (bad keys, shapes, values).

    ``path`` is the offending file, ``reason`` a one-line explanation.
    """

    def __init__(self, path: object, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class SkippedSource(MobError):
    """A source file that is valid but holds no motion (e.g. an AMASS ``shape.npz``)."""

    def __init__(self, path: object, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: skipped: {reason}")


class BodyModelError(MobError):
    """A body model cannot be loaded or cannot pose a sequence (missing model files...)."""


class StoreError(MobError):
    """A MOB store is missing, corrupt, or violates schema invariants."""


class StoreBusyError(StoreError):
    """Another live writer holds the store's writer lock (``mob_builder.store.lock``)."""


class StoreWriteError(StoreError):
    """Writing the store failed in its environment (full disk, read-only or permission-denied
    store, quota...): a failure of the run, never recorded against a source.

    ``store``, ``what`` (what was being written), ``errno_name`` (e.g. ``ENOSPC``) and
    ``detail`` are kept separately so that the error survives pickling from a worker.
    """

    def __init__(self, store: object, what: str, errno_name: str, detail: str) -> None:
        self.store, self.what, self.errno_name, self.detail = str(store), what, errno_name, detail
        super().__init__(f"{self.store}: {errno_name} while writing {what}: {detail}; nothing was recorded "
                         "against any source, rerun when the store is writable again")

    def __reduce__(self):
        return type(self), (self.store, self.what, self.errno_name, self.detail)

    @classmethod
    def from_os_error(cls, store: object, what: str, exc: OSError) -> StoreWriteError:
        import errno

        name = errno.errorcode.get(exc.errno, type(exc).__name__) if exc.errno else type(exc).__name__
        detail = exc.strerror or str(exc)
        if exc.filename:
            detail += f" ({exc.filename})"
        return cls(store, what, name, detail)


class ManifestError(MobError, ValueError):
    """A manifest file is malformed; the message names the file and the field."""
