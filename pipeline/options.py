"""How a build runs: one :class:`BuildOptions`, made once and passed to ingest and build.

The CLI makes it from its flags (``pipeline.cli``); Python callers make it directly or pass its
field names as keyword arguments to :func:`pipeline.ingest.ingest` / :func:`pipeline.build.build`.
Every default is the project's constant (``mob_builder.conventions``, ``mob_builder.splits``,
``mob_builder.store.lock``), never a retyped number.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from mob_builder.conventions import DEFAULT_SHARD_SIZE, MAX_SEQUENCE_SECONDS
from mob_builder.errors import MobError
from mob_builder.record import VoxelSpec
from mob_builder.splits import DEFAULT_TEST_FRACTION
from mob_builder.store.lock import DEFAULT_LOCK_TIMEOUT
from pipeline.tasks import BodySpec


@dataclass(frozen=True)
class BuildOptions:
    """Settings of one ingest or build run (checked once, here).

    spec: voxel unit and padding (metres). ``build`` takes unit and padding from its manifest.
    body_model: ``mannequin`` or ``smplx``; None: the mannequin (ingest), the manifest's (build).
    model_dir: folder of SMPL/SMPL-H/SMPL-X model files (``smplx``).
    shard_size: at most this many source files per shard.
    test_fraction: fraction of captures held out as the test split, in [0, 1]; ``build`` takes
        the manifest's.
    mirror: also store mirrored copies; None: the corpus's paper setting (all but AMASS).
        ``build`` takes each corpus manifest's.
    max_seconds: longest sequence ingested, seconds at its source rate; None: no limit.
    retry_failed: retry sources that failed in an earlier run.
    lock_timeout: seconds to wait for another writer of the store; 0: refuse at once.
    workers: LocalCluster worker processes; 0: run in this process.
    scheduler: address of a running dask scheduler (``tcp://host:8786``) used instead.
    progress: show progress bars.
    storage_options: fsspec options of a store given as a URL (``--storage-option key=value``:
        endpoint, credentials...); sent to the workers, never logged or recorded in the store.
    """

    spec: VoxelSpec = VoxelSpec()
    body_model: str | None = None
    model_dir: str | None = None
    shard_size: int = DEFAULT_SHARD_SIZE
    test_fraction: float = DEFAULT_TEST_FRACTION
    mirror: bool | None = None
    max_seconds: float | None = MAX_SEQUENCE_SECONDS
    retry_failed: bool = False
    lock_timeout: float = DEFAULT_LOCK_TIMEOUT
    workers: int = 2
    scheduler: str | None = None
    progress: bool = True
    storage_options: dict | None = field(default=None, repr=False, hash=False)

    def __post_init__(self) -> None:
        # Checked here so that a bad value is one usage error, not a failure of every source.
        if not 0.0 <= self.test_fraction <= 1.0:
            raise MobError(f"test_fraction must be in [0, 1], got {self.test_fraction}")
        if self.shard_size < 1:
            raise MobError(f"shard_size must be at least 1, got {self.shard_size}")
        if self.workers < 0:
            raise MobError(f"workers must be 0 or more, got {self.workers}")
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise MobError(f"max_seconds must be positive or None (no limit), got {self.max_seconds}")

    def body(self, default: str | None = None) -> BodySpec:
        """The body model to pose with: ``body_model``, else ``default``, else BodySpec's (the mannequin)."""
        name = self.body_model or default
        return BodySpec(name, self.model_dir) if name else BodySpec(model_dir=self.model_dir)

    def replace(self, **changes: object) -> BuildOptions:
        """A copy with ``changes`` (field names) applied. ``body=BodySpec(...)`` is accepted for
        ``body_model`` and ``model_dir`` together; any other name raises TypeError naming it."""
        if "body" in changes:
            body = changes.pop("body")
            if body is not None:
                changes.update(body_model=body.name, model_dir=body.model_dir)
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise TypeError(f"unknown build option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return dataclasses.replace(self, **changes) if changes else self


def resolve(options: BuildOptions | None, changes: dict[str, object]) -> BuildOptions:
    """``options`` (default: :class:`BuildOptions`) with keyword ``changes`` applied."""
    return (options or BuildOptions()).replace(**changes)
