"""Manifests: one YAML per corpus (``manifests/corpora/*.yaml``) and the build (``manifests/mob.yaml``).

Both are schema-checked: a missing field, an unknown field (a typo) or a wrong type fails with
a :class:`~mob_builder.errors.ManifestError` naming the file and the field. A corpus manifest
must also agree with its adapter (family, up axis, mirror flag).
"""

from __future__ import annotations

import difflib
from dataclasses import MISSING, dataclass, fields
from pathlib import Path

import yaml

from mob_builder.conventions import DEFAULT_PADDING, DEFAULT_UNIT
from mob_builder.errors import ManifestError
from mob_builder.splits import DEFAULT_TEST_FRACTION

MANIFEST_DIR = Path(__file__).resolve().parents[1] / "manifests"


@dataclass(frozen=True)
class Citation:
    repository: str
    file: str


@dataclass(frozen=True)
class CorpusManifest:
    """What a user needs to know to obtain and build one corpus (see ``manifests/corpora``)."""

    name: str
    title: str
    homepage: str
    licence: str
    obtain: str
    adapter: str
    family: str
    native_fps: float | str  # a number, or a note such as "stored per file"
    up_axis: str
    units: str
    mirror: bool
    expected_sequences: int
    exclusions: list
    format_source: list
    layout: str
    notes: str = ""


@dataclass(frozen=True)
class CorpusEntry:
    name: str
    path: str  # relative to the data root


@dataclass(frozen=True)
class BuildManifest:
    """The full MOB build: which corpora, where below ``MOB_DATA_ROOT``, and how."""

    mob_manifest_version: int
    corpora: list
    unit: float = DEFAULT_UNIT
    padding: float = DEFAULT_PADDING
    body_model: str = "mannequin"
    test_fraction: float = DEFAULT_TEST_FRACTION
    store: str = "mob.zarr"


_TYPES = {str: "a string", int: "an integer", float: "a number", bool: "true or false", list: "a list"}


def _check(cls, data: object, path: Path, where: str = "") -> dict:
    if not isinstance(data, dict):
        raise ManifestError(f"{path}: {where or 'top level'} must be a mapping, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    for key in data:
        if key not in known:
            hint = difflib.get_close_matches(str(key), known, n=1)
            suggestion = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise ManifestError(f"{path}: unknown field {where}{key!r}{suggestion}")
    out = {}
    for name, f in known.items():
        if name not in data:
            if f.default is not MISSING:  # optional field
                continue
            raise ManifestError(f"{path}: missing field {where}{name!r}")
        value = data[name]
        annotation = str(f.type)
        expected = [t for t in (bool, int, float, str, list) if t.__name__ in annotation.split(" | ")]
        ok = any(isinstance(value, t) and not (t is int and isinstance(value, bool))
                 or (t is float and isinstance(value, int) and not isinstance(value, bool)) for t in expected)
        if expected and not ok:
            wants = " or ".join(_TYPES[t] for t in expected)
            raise ManifestError(f"{path}: field {where}{name!r} must be {wants}, got {value!r}")
        out[name] = value
    return out


def _load_yaml(path: Path) -> object:
    try:
        return yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise ManifestError(f"{path}: no such manifest") from None
    except yaml.YAMLError as exc:
        raise ManifestError(f"{path}: not valid YAML: {exc}") from None


def load_corpus_manifest(path: Path) -> CorpusManifest:
    data = _check(CorpusManifest, _load_yaml(path), Path(path))
    for i, item in enumerate(data["format_source"]):
        _check(Citation, item, Path(path), f"format_source[{i}].")
    if data["family"] not in ("smpl", "smplh", "smplx"):
        raise ManifestError(f"{path}: field 'family' must be smpl, smplh or smplx, got {data['family']!r}")
    if not data["format_source"]:
        raise ManifestError(f"{path}: field 'format_source' must cite at least one repository and file")
    manifest = CorpusManifest(**data)
    if manifest.name != Path(path).stem:
        raise ManifestError(f"{path}: field 'name' is {manifest.name!r} but the file is {Path(path).name}")
    _agree_with_adapter(manifest, Path(path))
    return manifest


def _agree_with_adapter(manifest: CorpusManifest, path: Path) -> None:
    from mob_builder.corpora import get_corpus
    from mob_builder.errors import MobError

    try:
        adapter = get_corpus(manifest.adapter)
    except MobError as exc:
        raise ManifestError(f"{path}: field 'adapter': {exc}") from None
    for field_name, value in (("family", adapter.family), ("up_axis", adapter.up_axis), ("mirror", adapter.mirror)):
        if getattr(manifest, field_name) != value:
            raise ManifestError(f"{path}: field {field_name!r} is {getattr(manifest, field_name)!r} but adapter "
                                f"{adapter.name!r} says {value!r}")


def corpus_manifests(folder: Path = MANIFEST_DIR / "corpora") -> dict[str, CorpusManifest]:
    """Every corpus manifest of the repository, by name."""
    return {m.name: m for m in (load_corpus_manifest(p) for p in sorted(Path(folder).glob("*.yaml")))}


def load_build_manifest(path: Path) -> BuildManifest:
    data = _check(BuildManifest, _load_yaml(path), Path(path))
    if data["mob_manifest_version"] != 1:
        raise ManifestError(f"{path}: field 'mob_manifest_version' must be 1, got {data['mob_manifest_version']!r}")
    entries = []
    for i, item in enumerate(data["corpora"]):
        entries.append(CorpusEntry(**_check(CorpusEntry, item, Path(path), f"corpora[{i}].")))
    data["corpora"] = entries
    manifest = BuildManifest(**data)
    known = corpus_manifests(Path(path).parent / "corpora")
    for entry in manifest.corpora:
        if entry.name not in known:
            raise ManifestError(f"{path}: corpora entry {entry.name!r} has no manifests/corpora/{entry.name}.yaml")
    return manifest
