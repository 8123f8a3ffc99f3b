"""The corpus-adapter protocol and registry.

An adapter knows one corpus *as its official release ships it*: which files hold motion,
how to read them, and how to turn them into :class:`~mob_builder.motion.MotionSequence`
objects in our world frame (z up, metres) at the source's native frame rate. Unit and axis
conversion happen only inside adapters; everything downstream sees one convention.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import ClassVar

import numpy as np

from mob_builder.errors import MobError, SourceError
from mob_builder.motion import MotionSequence


class CorpusAdapter:
    """Base class of corpus adapters; subclasses set the class attributes and ``read``.

    name: registry key (``"amass"``).
    family: body-model family of the corpus ("smpl", "smplh", "smplx").
    native_fps: the corpus's frame rate where files do not store one (None: stored per file).
    up_axis: the up axis of the released files ("z" or "y" or "camera").
    patterns: glob patterns (relative to the corpus root) of the source files.
    mirror: whether the paper mirror-augments this corpus (all but AMASS).
    member_glob: for corpora that ship one file per frame (PROX-D, EgoBody, BEHAVE): the tail,
        relative to a sequence folder, of the patterns that end in it. A file matching such a
        pattern is a *member*, and the source is its folder (the part of the match before the
        tail), read as one sequence; patterns without the tail still name file sources.
    folder_extras: further files of a folder source, relative to it, whose bytes are part of it
        (BEHAVE's ``info.json``): with the members they make up :meth:`source_files`.
    """

    name: ClassVar[str] = ""
    family: ClassVar[str] = ""
    native_fps: ClassVar[float | None] = None
    up_axis: ClassVar[str] = "z"
    patterns: ClassVar[tuple[str, ...]] = ()
    mirror: ClassVar[bool] = True
    #: True for the paper's corpora (each has a manifest); False for generic format readers
    paper_corpus: ClassVar[bool] = True
    member_glob: ClassVar[str] = ""
    folder_extras: ClassVar[tuple[str, ...]] = ()

    def __init_subclass__(cls, **kwargs: object) -> None:
        super().__init_subclass__(**kwargs)
        if cls.member_glob:
            # a folder is found as the match minus a fixed number of trailing parts, so the tail
            # may not hold "**" (its depth would vary) and some pattern must end in it
            if "**" in cls.member_glob:
                raise TypeError(f"{cls.__name__}.member_glob {cls.member_glob!r} must not hold '**'")
            if not any(cls._member_depth(pattern) is not None for pattern in cls.patterns):
                raise TypeError(f"{cls.__name__}: no pattern ends in member_glob {cls.member_glob!r}")

    def __init__(self, **options: object) -> None:
        if options:
            raise MobError(f"corpus {self.name!r} takes no options (got {', '.join(sorted(options))})")

    #: The body model that will pose what this adapter reads (None: the default body, the
    #: mannequin); set with :meth:`use_body`. Its rest pelvis is the pivot of every frame change.
    body: object | None = None

    def use_body(self, body: object) -> CorpusAdapter:
        """Pose-exact frame changes for ``body`` (a :class:`~mob_builder.body.BodyModel`); returns self."""
        self.body = body
        return self

    def rest_pelvis(self, seq: MotionSequence) -> np.ndarray:
        """J0 ``[3]`` (metres, body frame) of the body that poses ``seq``, betas included: the point
        SMPL's root turns about. A change of frame of a translation is exact only about it
        (``R (trans + J0) - J0 + t``, :meth:`MotionSequence.rotate_world`)."""
        body = self.body if self.body is not None else default_body()
        return np.asarray(body.rest_pelvis(seq), dtype=np.float64).reshape(3)

    def change_frame(self, seq: MotionSequence, rotation: np.ndarray, translation: np.ndarray | None = None,
                     ) -> MotionSequence:
        """``seq`` re-expressed by the world change ``p -> R p + t``, exact about the posing body's pelvis."""
        return seq.rotate_world(rotation, translation, pelvis=self.rest_pelvis(seq))

    def options(self) -> dict:
        """The options this adapter was made with (passed on to workers)."""
        return {}

    def discover(self, root: Path) -> list[Path]:
        """Sources under ``root``, sorted, as absolute paths: the files matching :attr:`patterns`,
        and for patterns ending in :attr:`member_glob` the folders holding matching members."""
        root = Path(root)
        found = set()
        for pattern in self.patterns:
            depth = self._member_depth(pattern)
            for match in root.glob(pattern):
                if not match.is_file():
                    continue
                if depth is None:
                    found.add(match)
                elif self.is_source_folder(match.parents[depth]):
                    found.add(match.parents[depth])
        return sorted(found)

    @classmethod
    def _member_depth(cls, pattern: str) -> int | None:
        """For a pattern ``<folder>/<member_glob>``: how many parents up from a match its folder
        is (``match.parents[depth]``); None for a pattern of file sources."""
        if not cls.member_glob or not pattern.endswith("/" + cls.member_glob):
            return None
        return len(PurePosixPath(cls.member_glob).parts) - 1

    def is_source_folder(self, folder: Path) -> bool:
        """Whether a folder holding members is a source (adapters narrow what the glob allows)."""
        return True

    def describe(self) -> dict:
        """Class-level facts (for ``mob-builder corpora`` and manifest cross-checks)."""
        return {"name": self.name, "family": self.family, "native_fps": self.native_fps,
                "up_axis": self.up_axis, "mirror": self.mirror, "patterns": list(self.patterns)}

    def source_files(self, path: Path) -> list[Path]:
        """Every file whose bytes make up source ``path``, sorted: the file itself; for a folder
        its members and :attr:`folder_extras` (images, meshes beside them do not change the
        motion), or every file below it where the adapter declares no :attr:`member_glob`."""
        path = Path(path)
        if path.is_file():
            return [path]
        if not self.member_glob:
            return sorted(p for p in path.rglob("*") if p.is_file())
        files = set()
        for glob in (self.member_glob, *self.folder_extras):
            files.update(p for p in path.glob(glob) if p.is_file())
        return sorted(files)

    def source_sha256(self, path: Path) -> str:
        """Content hash of a source (resuming skips sources whose hash is already stored)."""
        files = self.source_files(path)
        if len(files) == 1 and Path(files[0]) == Path(path):
            return file_sha256(path)
        digest = hashlib.sha256()
        for member in files:
            rel = Path(member).relative_to(path).as_posix() if Path(member).is_relative_to(path) else str(member)
            digest.update(f"{rel}\x00{file_sha256(member)}\n".encode())
        return digest.hexdigest()

    def read(self, path: Path, root: Path) -> list[MotionSequence]:
        """All sequences (one per person) in one source file, z-up, metres, native fps.

        Raises :class:`~mob_builder.errors.SourceError` for unreadable or invalid files and
        :class:`~mob_builder.errors.SkippedSource` for valid files that hold no motion.
        """
        raise NotImplementedError

    def sequence(self, path: Path, root: Path, *, poses: np.ndarray, trans: np.ndarray, betas: np.ndarray,
                 gender: object, fps: float | None = None, family: str | None = None, person: int = 0,
                 meta: dict | None = None) -> MotionSequence:
        """A :class:`~mob_builder.motion.MotionSequence` of source ``path`` with the provenance this
        adapter knows: corpus name, source id (``path`` relative to ``root``), body family
        (:attr:`family` unless the file decides, as AMASS's do) and frame rate (:attr:`native_fps`
        unless the file stores one). The adapter passes what its format decides: ``poses``
        ``[T, 52, 3]`` axis-angle, ``trans`` ``[T, 3]`` metres, ``betas`` ``[B]``, ``gender``, the
        ``person`` index in a multi-person file and ``meta`` notes (``capture`` groups sources
        for the split; without it a source is its own capture).
        """
        rate = self.native_fps if fps is None else fps
        if rate is None:
            raise TypeError(f"{type(self).__name__}: fps is stored per file, pass it to sequence()")
        return MotionSequence(poses=poses, trans=trans, betas=betas, gender=gender, fps=rate,
                              family=family or self.family, source=self.relative(path, root), corpus=self.name,
                              person=person, meta={} if meta is None else meta)

    @staticmethod
    def relative(path: Path, root: Path) -> str:
        """``path`` relative to the corpus root, with forward slashes (the stored source id)."""
        try:
            return Path(path).resolve().relative_to(Path(root).resolve()).as_posix()
        except ValueError:
            return Path(path).name


_DEFAULT_BODY: list[object] = []


def default_body() -> object:
    """The body ``mob-builder`` poses with unless told otherwise (the mannequin), loaded once."""
    if not _DEFAULT_BODY:
        from mob_builder.body import load_body_model

        _DEFAULT_BODY.append(load_body_model("mannequin"))
    return _DEFAULT_BODY[0]


_REGISTRY: dict[str, type[CorpusAdapter]] = {}


def register_corpus(cls: type[CorpusAdapter]) -> type[CorpusAdapter]:
    """Class decorator: add an adapter to the registry under ``cls.name``."""
    if not cls.name:
        raise TypeError(f"{cls.__name__} has no name")
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"corpus {cls.name!r} is registered twice")
    _REGISTRY[cls.name] = cls
    return cls


def get_corpus(name: str, options: dict | None = None) -> CorpusAdapter:
    """An adapter instance by name (with adapter ``options``); a clear error lists the known names."""
    from mob_builder import corpora  # noqa: F401  (importing registers every adapter)

    try:
        cls = _REGISTRY[name]
    except KeyError:
        known = ", ".join(sorted(_REGISTRY))
        raise MobError(f"unknown corpus {name!r}; known corpora: {known}") from None
    return cls(**(options or {}))


def list_corpora() -> list[str]:
    from mob_builder import corpora  # noqa: F401

    return sorted(_REGISTRY)


def file_sha256(path: Path, block: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes (the source identity used for resuming)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(block), b""):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass(frozen=True)
class SourceRef:
    """One source file of one corpus, as planned by the driver."""

    corpus: str
    path: str  # absolute path or URL of the file
    source_id: str  # path relative to the corpus root (stored)
    sha256: str
    size: int


def guarded_read(path: Path, reader: Callable[[], object]) -> object:
    """Run ``reader`` turning low-level failures (truncated zip, bad pickle...) into SourceError."""
    try:
        return reader()
    except MobError:
        raise
    except (OSError, EOFError, ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
        raise SourceError(path, f"cannot read file ({type(exc).__name__}: {exc})") from exc
    except Exception as exc:  # zipfile.BadZipFile, pickle.UnpicklingError, ...
        raise SourceError(path, f"cannot read file ({type(exc).__name__}: {exc})") from exc
