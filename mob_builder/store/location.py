"""Where a store lives: the one function that tells a local path from an fsspec URL.

Every command and function that takes a store (``--out``, ``STORE``, ``--shards``) passes it
through :func:`store_location` first. A local path (or a ``file://`` URL) becomes an absolute path
string, opened with zarr's local store (and locked with ``flock``, :mod:`mob_builder.store.lock`);
``<protocol>://...`` of a protocol fsspec knows stays a URL (``s3://bucket/mob.zarr``,
``memory://mob.zarr``, ``gcs://...``), opened through fsspec with the caller's storage options.
Anything else that contains ``://`` is refused naming its protocol: before this check,
``--out file:///data/mob.zarr`` went through ``pathlib`` and wrote into a folder called ``file:``.
"""

from __future__ import annotations

import re
from pathlib import Path

from mob_builder.errors import MobError

#: Protocols that name this machine's file system (``file:///data/mob.zarr`` = ``/data/mob.zarr``).
LOCAL_PROTOCOLS = ("file", "local")
_URL = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*)://(.*)$", re.DOTALL)


class StoreLocationError(MobError):
    """A store argument that is neither a local path nor a URL of a known fsspec protocol."""


def url_protocol(store: str | Path) -> str | None:
    """The protocol of ``store`` (``s3`` of ``s3://bucket/x``), None for a plain path."""
    match = _URL.match(str(store))
    return match.group(1).lower() if match else None


def known_protocols() -> set[str]:
    """The protocols fsspec has an implementation for (installed or not: s3 needs s3fs)."""
    from fsspec.registry import known_implementations, registry

    return set(known_implementations) | set(registry)


def store_location(store: str | Path) -> str:
    """``store`` as every reader and writer takes it: an absolute local path, or a URL.

    :class:`StoreLocationError` for ``foo://bar`` (a protocol fsspec does not know) and for a URL
    with nothing after ``://``."""
    text = str(store)
    protocol = url_protocol(text)
    if protocol is None:
        if "://" in text:
            raise StoreLocationError(f"{text}: not a path or URL (a URL is <protocol>://<location>)")
        return str(Path(text).expanduser().resolve())
    rest = _URL.match(text).group(2)
    if protocol in LOCAL_PROTOCOLS:
        if not rest.startswith("/"):
            raise StoreLocationError(f"{text}: a {protocol}:// URL needs an absolute path ({protocol}:///data/mob.zarr)")
        return str(Path(rest).resolve())
    if protocol not in known_protocols():
        raise StoreLocationError(f"{text}: unknown protocol {protocol!r} (a store is a local path or an fsspec URL "
                                 "such as s3://bucket/mob.zarr or memory://mob.zarr)")
    if not rest.strip("/"):
        raise StoreLocationError(f"{text}: the URL names no location after {protocol}://")
    return f"{protocol}://{rest.rstrip('/')}"


def is_url(location: str) -> bool:
    """Whether a :func:`store_location` result is a URL (not a local path)."""
    return url_protocol(location) is not None


def parse_storage_options(pairs: list[str] | tuple[str, ...] | None) -> dict[str, object]:
    """``["key=value", ...]`` (``--storage-option``, repeatable) -> fsspec storage options.

    A value is parsed as JSON where it is JSON (``anon=true``, ``client_kwargs={"endpoint_url": ...}``),
    else kept as text; a dotted key nests (``client_kwargs.endpoint_url=http://127.0.0.1:9000``).
    Values are never echoed in messages: they often hold credentials."""
    import json

    options: dict[str, object] = {}
    for number, pair in enumerate(pairs or (), 1):
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep or not key:  # the text itself is not shown: it may be a secret typed without its key
            raise MobError(f"--storage-option number {number}: expected KEY=VALUE")
        try:
            parsed = json.loads(value)
        except ValueError:
            parsed = value
        target = options
        *parents, leaf = key.split(".")
        for part in parents:
            target = target.setdefault(part, {})
            if not isinstance(target, dict):
                raise MobError(f"--storage-option {key}: {part} is given both as a value and as a group")
        target[leaf] = parsed
    return options
