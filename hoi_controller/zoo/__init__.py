"""The model zoo: trained controllers people download, verify and run by name.

``hoi_controller/zoo/registry.json`` holds one entry per checkpoint: its weights file (shipped
under ``hoi_controller/zoo/weights/`` and/or fetched from ``url``), the file's sha256 and size,
the resolved config and feature layout, the stores it was trained on (content hash and
sequence counts, :func:`mob_builder.store.summary.content_hash`), its licence, and the metrics
``hoi-eval`` measured for it. Entries are written by :func:`register` from an evaluation report
(``metrics.json``, whose checkpoint sha256 must be the registered file's): never by hand.

Weights are safetensors (:mod:`hoi_controller.zoo.weights`): loading never unpickles.
:func:`download` fetches ``https://`` or ``file://`` URLs into the cache (``$HOI_ZOO_CACHE``, else
``~/.cache/hoi-zoo``) through a partial file that is renamed only once its sha256 matches; a
cached or shipped file is used offline. :func:`verify` re-hashes the local file.
:func:`load` gives a :class:`~hoi_controller.policy.Policy`; ``load_policy("demo-tiny")`` is the
same. ``$HOI_ZOO_REGISTRY`` points at another registry file (tests, private zoos).

Ablations: an entry may say ``"ablation_of": "demo-tiny", "ablation": "w/o occupancy"`` (one of
:data:`ABLATIONS`); reading the registry checks that the target is an entry (not itself an
ablation) and that the entry's config really switches that part off (the target's leaves it on).
:func:`ablations_of` lists them; ``hoi-eval --checkpoint NAME`` adds a row for each.
"""

from __future__ import annotations

import datetime
import hashlib
import http.client
import json
import os
import re
import urllib.parse
import urllib.request
from pathlib import Path

from hoi_controller.policy import file_sha256 as sha256_file
from hoi_controller.zoo.weights import WEIGHTS_SUFFIX, WeightsError, read_weights, write_weights
from mob_builder.errors import MobError

ZOO_DIR = Path(__file__).resolve().parent
REGISTRY_FORMAT = 1
#: Download chunk (bytes).
CHUNK = 1 << 20
NAME_PATTERN = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")
#: An entry's ``file``: a plain file name inside ``weights/`` beside the registry (no ``..``,
#: no sub-folders, no absolute path), as :func:`register` writes it.
FILE_PATTERN = re.compile(r"^weights/[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
SHA256_PATTERN = re.compile(r"^[0-9a-f]{64}$")
#: The paper's ablations (Table 1, in its row order) -> the config ``(section, key)`` that is false in such a model.
ABLATIONS: dict[str, tuple[str, str]] = {
    "w/o occupancy": ("model", "use_occupancy"),
    "w/o L_pen": ("loss", "use_penetration"),
    "w/o L_field": ("loss", "use_field"),
    "w/o FR": ("model", "field_regulation"),
}


class ZooError(MobError):
    """A zoo name, registry entry, download or weights file that cannot be used; names the file."""


def registry_path() -> Path:
    """The registry in use: ``$HOI_ZOO_REGISTRY`` or the package's ``registry.json``."""
    return Path(os.environ.get("HOI_ZOO_REGISTRY") or ZOO_DIR / "registry.json")


def cache_dir() -> Path:
    """Where downloads go: ``$HOI_ZOO_CACHE`` or ``~/.cache/hoi-zoo``."""
    return Path(os.environ.get("HOI_ZOO_CACHE") or Path.home() / ".cache" / "hoi-zoo")


def read_registry(path: Path | None = None) -> dict:
    """The registry ``{"format": 1, "models": {name: entry}}`` (an absent file is an empty zoo)."""
    path = path or registry_path()
    if not path.exists():
        return {"format": REGISTRY_FORMAT, "models": {}}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ZooError(f"{path}: not a readable zoo registry ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != REGISTRY_FORMAT or not isinstance(data.get("models"), dict):
        raise ZooError(f"{path}: not a zoo registry of format {REGISTRY_FORMAT}")
    for name, item in data["models"].items():
        _check_entry(path, name, item)
    for name, item in data["models"].items():
        _check_ablation(f"{path}: entry {name!r}", name, item, data["models"])
    return data


def ablation_switch(config: dict, label: str) -> bool | None:
    """The value of ablation ``label``'s switch (:data:`ABLATIONS`) in ``config`` (a
    :meth:`~hoi_controller.config.Config.to_dict` dict), None when the config lacks it."""
    section, key = ABLATIONS[label]
    part = config.get(section) if isinstance(config, dict) else None
    value = part.get(key) if isinstance(part, dict) else None
    return value if isinstance(value, bool) else None


def _check_ablation(where: str, name: str, item: dict, models: dict) -> None:
    """Refuse (:class:`ZooError` naming ``where`` and the field or config key) an ablation entry
    whose target is missing or itself an ablation, whose label is not one of :data:`ABLATIONS`,
    or whose config does not switch that part off (or whose target's does not leave it on)."""
    target, label = item.get("ablation_of"), item.get("ablation")
    if target is None and label is None:
        return
    if target is None or label is None:
        raise ZooError(f"{where}: fields 'ablation_of' and 'ablation' go together (got only "
                       f"{'ablation' if target is None else 'ablation_of'!r})")
    if not isinstance(label, str) or label not in ABLATIONS:
        raise ZooError(f"{where}: field 'ablation' must be one of {', '.join(map(repr, ABLATIONS))}, got {label!r}")
    if not isinstance(target, str) or target == name or target not in models:
        raise ZooError(f"{where}: field 'ablation_of' must name another model of the zoo, got {target!r} "
                       f"(known: {', '.join(sorted(set(models) - {name})) or 'none'})")
    if models[target].get("ablation_of") is not None:
        raise ZooError(f"{where}: field 'ablation_of' names {target!r}, itself an ablation; name the full model")
    section, key = ABLATIONS[label]
    own = ablation_switch(item.get("config"), label)
    if own is not False:
        raise ZooError(f"{where}: ablation {label!r} needs config {section}.{key} false, got "
                       f"{'missing' if own is None else str(own).lower()}: its weights are not that ablation")
    theirs = ablation_switch(models[target].get("config"), label)
    if theirs is not True:
        raise ZooError(f"{where}: ablation {label!r} of {target!r} needs {target!r}'s config {section}.{key} true, "
                       f"got {'missing' if theirs is None else str(theirs).lower()}")


def ablations_of(name: str) -> list[tuple[str, str]]:
    """``[(ablation label, zoo name)]`` of the registered ablations of ``name``, in
    :data:`ABLATIONS` order (then by name)."""
    models = read_registry()["models"]
    found = [(item["ablation"], other) for other, item in models.items() if item.get("ablation_of") == name]
    order = list(ABLATIONS)
    return sorted(found, key=lambda pair: (order.index(pair[0]), pair[1]))


def _check_entry(path: Path, name: str, item: object) -> None:
    """Refuse (:class:`ZooError` naming the registry, entry and field) an entry whose values
    would build paths outside the cache or the registry's ``weights/``, or that lacks a field."""
    where = f"{path}: entry {name!r}"
    if not NAME_PATTERN.match(name):
        raise ZooError(f"{where}: the name must be lower-case letters, digits, '.', '_' and '-' (at most 64)")
    if not isinstance(item, dict):
        raise ZooError(f"{where}: not a JSON object")
    if not isinstance(item.get("sha256"), str) or not SHA256_PATTERN.match(item["sha256"]):
        raise ZooError(f"{where}: field 'sha256' must be 64 lower-case hex digits, got {item.get('sha256')!r}")
    size = item.get("bytes")
    if not isinstance(size, int) or isinstance(size, bool) or size <= 0:
        raise ZooError(f"{where}: field 'bytes' must be a positive integer, got {size!r}")
    file = item.get("file")
    if file is not None and not (isinstance(file, str) and FILE_PATTERN.match(file) and ".." not in file):
        raise ZooError(f"{where}: field 'file' must be a plain file name inside weights/, got {file!r}")
    url = item.get("url")
    if url is not None and not isinstance(url, str):
        raise ZooError(f"{where}: field 'url' must be a string, got {url!r}")


def names() -> list[str]:
    return sorted(read_registry()["models"])


def is_zoo_name(source: str | os.PathLike) -> bool:
    """True when ``source`` is a name in the registry (and not an existing path)."""
    text = str(source)
    return not Path(text).exists() and text in read_registry()["models"]


def entry(name: str) -> dict:
    """The registry entry of ``name``; an unknown name raises :class:`ZooError` listing the known ones."""
    models = read_registry()["models"]
    if name not in models:
        raise ZooError(f"no model {name!r} in the zoo ({registry_path()}); known: {', '.join(sorted(models)) or 'none'}")
    return models[name]


def shipped_path(name: str, item: dict) -> Path | None:
    """The weights file shipped with the package for ``name`` (``file`` relative to the registry)."""
    return (registry_path().parent / item["file"]) if item.get("file") else None


def cached_path(name: str, item: dict) -> Path:
    return cache_dir() / f"{name}-{item['sha256'][:16]}{WEIGHTS_SUFFIX}"


def local_path(name: str) -> Path | None:
    """The local weights file of ``name`` (shipped first, then the cache), or None."""
    item = entry(name)
    for path in (shipped_path(name, item), cached_path(name, item)):
        if path is not None and path.is_file():
            return path
    return None


def verify(name: str) -> Path:
    """Re-hash the local weights of ``name`` against the registry and read them back; the path.

    Raises :class:`ZooError` naming the file and both hashes on a mismatch (corrupted or
    truncated), or naming the file when it is missing or unreadable.
    """
    item = entry(name)
    path = local_path(name)
    if path is None:
        raise ZooError(f"{name}: no local weights (looked for {shipped_path(name, item) or '-'} and "
                       f"{cached_path(name, item)}); run `hoi-zoo download {name}`")
    got = sha256_file(path)
    if got != item["sha256"]:
        size = path.stat().st_size
        raise ZooError(f"{path}: sha256 {got} does not match the registry's {item['sha256']} for {name} "
                       f"({size:,} bytes, the registry says {item['bytes']:,}: the file is corrupted or truncated)")
    try:
        read_weights(path)
    except WeightsError as exc:
        raise ZooError(str(exc)) from None
    return path


def download(name: str, force: bool = False, progress: bool = True) -> Path:
    """The verified local weights of ``name``, fetched into the cache first when needed.

    A shipped or cached file whose sha256 matches is used without any network access (offline
    use). Otherwise ``url`` (https or file) is streamed into a partial file beside the cache
    entry, hashed on the way, refused past the registry's size, and renamed into place only if
    size and sha256 match; a failed or interrupted download leaves no cache entry.
    """
    item = entry(name)
    if not force:
        path = local_path(name)
        if path is not None and sha256_file(path) == item["sha256"]:
            return path
    url = item.get("url")
    if not url:
        raise ZooError(f"{name}: no local weights and no url in the registry to download them from")
    scheme = urllib.parse.urlparse(url).scheme
    if scheme not in ("https", "file"):
        raise ZooError(f"{name}: url {url!r} is not https:// or file://")
    target = cached_path(name, item)
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(f".{target.name}.{os.getpid()}.partial")
    expected, limit = item["sha256"], int(item["bytes"])
    digest, size = hashlib.sha256(), 0
    try:
        from tqdm import tqdm

        with urllib.request.urlopen(url, timeout=60) as response, open(partial, "wb") as out, \
                tqdm(total=limit, unit="B", unit_scale=True, desc=f"download {name}", disable=not progress) as bar:
            while True:
                block = response.read(CHUNK)
                if not block:
                    break
                size += len(block)
                if size > limit:
                    raise ZooError(f"{url}: more than the registry's {limit:,} bytes for {name}; refused")
                digest.update(block)
                out.write(block)
                bar.update(len(block))
        if size != limit:
            raise ZooError(f"{url}: got {size:,} of {limit:,} bytes for {name} (truncated download); nothing cached")
        got = digest.hexdigest()
        if got != expected:
            raise ZooError(f"{url}: sha256 {got} does not match the registry's {expected} for {name}; nothing cached")
        os.replace(partial, target)
    except (OSError, http.client.HTTPException) as exc:  # IncompleteRead is no OSError
        raise ZooError(f"{url}: download of {name} failed ({type(exc).__name__}: {exc}); nothing cached") from None
    finally:
        partial.unlink(missing_ok=True)
    return target


def resolve(name: str) -> Path:
    """Verified local weights of zoo model ``name`` (downloaded first when not local)."""
    return download(name, progress=False)


def load(name: str, device="cpu"):
    """The zoo model ``name`` as a :class:`~hoi_controller.policy.Policy` (verified, never unpickled)."""
    from hoi_controller.policy import load_policy

    return load_policy(name, device=device)


# --- register -----------------------------------------------------------------------------------


def checkpoint_weights(path: Path):
    """``(state, config, trained)`` of a training checkpoint (``.pt``, read with
    ``weights_only=True``) or a weights file (``.safetensors``)."""
    from hoi_controller.config import Config

    if path.suffix == WEIGHTS_SUFFIX:
        try:
            weights = read_weights(path)
        except WeightsError as exc:
            raise ZooError(str(exc)) from None
        return weights.state, weights.config, weights.meta
    from hoi_controller.train import TrainingInputError, load_checkpoint

    try:
        payload = load_checkpoint(path)
        config = Config.from_dict(payload["config"])
    except (TrainingInputError, MobError) as exc:
        raise ZooError(str(exc)) from None
    trained = {"step": int(payload["step"]), "stores": [str(s) for s in payload.get("stores", [])],
               "code_version": str(payload.get("code_version", "")),
               "contact_rule": str(payload.get("contact_rule", "") or "")}
    return payload["model"], config, trained


def read_report(report: Path) -> dict:
    """``report/metrics.json`` written by ``hoi-eval``."""
    path = report / "metrics.json" if report.is_dir() else report
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ZooError(f"{path}: not a readable hoi-eval report ({exc})") from None
    for key in ("checkpoint", "rows", "stores", "clips"):
        if key not in data:
            raise ZooError(f"{path}: not a hoi-eval report (no {key!r})")
    return data


def _store_record(path: str) -> dict:
    from mob_builder.store.summary import content_hash

    try:
        return {"store": Path(path).name, **content_hash(path)}
    except MobError as exc:
        raise ZooError(f"the checkpoint's training store {path} cannot be read to record its hash ({exc})") from None


def register(checkpoint: str | os.PathLike, report: str | os.PathLike, name: str, licence: str = "Apache-2.0",
             description: str = "", url: str | None = None, registry: Path | None = None,
             ablation_of: str | None = None, ablation: str | None = None) -> dict:
    """Add (or replace) zoo entry ``name`` for ``checkpoint`` with the metrics of ``report``.

    The report must have evaluated exactly this checkpoint file (its recorded sha256). The
    weights are written as ``weights/<name>.safetensors`` beside the registry; the entry's
    ``url`` (optional) says where others download them. ``ablation_of`` and ``ablation`` (both
    or neither) register it as that ablation of another entry, checked against the
    checkpoint's config before anything is written. Registry and weights are written beside
    and renamed. Returns the entry.
    """
    checkpoint, report = Path(checkpoint), Path(report)
    if not NAME_PATTERN.match(name):
        raise ZooError(f"zoo name {name!r}: use lower-case letters, digits, '.', '_' and '-' (at most 64)")
    if not checkpoint.is_file():
        raise ZooError(f"{checkpoint}: no such checkpoint")
    data = read_report(report)
    evaluated = data["checkpoint"].get("sha256")
    actual = sha256_file(checkpoint)
    if evaluated != actual:
        raise ZooError(f"{report}: the report evaluated a checkpoint with sha256 {evaluated}, but {checkpoint} has "
                       f"{actual}: evaluate this checkpoint first (hoi-eval --checkpoint {checkpoint})")
    state, config, trained = checkpoint_weights(checkpoint)
    registry = registry or registry_path()
    zoo = read_registry(registry)
    marks = {k: v for k, v in (("ablation_of", ablation_of), ("ablation", ablation)) if v is not None}
    # the zoo as it will be, checked before anything is written (an entry replaced under an
    # ablation must still leave the ablated part on)
    planned = {**zoo["models"], name: {**marks, "config": config.to_dict()}}
    for other, planned_item in planned.items():
        _check_ablation(f"{checkpoint} as {name!r}" if other == name else f"{registry}: entry {other!r}", other,
                        planned_item, planned)
    weights = write_weights(registry.parent / "weights" / f"{name}{WEIGHTS_SUFFIX}", state, config, trained)
    from mob_builder.canonical.features import FEATURE_LAYOUT_VERSION

    item = {
        "description": description, "licence": licence,
        "file": weights.relative_to(registry.parent).as_posix(), "url": url,
        "sha256": sha256_file(weights), "bytes": weights.stat().st_size,
        "config": config.to_dict(), "feature_layout_version": FEATURE_LAYOUT_VERSION,
        "parameters": int(sum(v.numel() for k, v in state.items() if not k.startswith("normalizer."))),
        "trained": {"step": trained.get("step"), "code_version": trained.get("code_version"),
                    "stores": [_store_record(s) for s in trained.get("stores", [])]},
        "metrics": data["rows"],
        "eval": {"stores": [dict(s, store=Path(str(s.get("store", ""))).name) for s in data["stores"]],
                 "split": data.get("split"), "clips": data["clips"],
                 "seed": data.get("seed"), "checkpoint_sha256": evaluated,
                 "baselines": {label: {"source": str(b.get("source")), "sha256": b.get("sha256")}
                               for label, b in (data.get("baselines") or {}).items() if isinstance(b, dict)},
                 "report_sha256": sha256_file(report / "metrics.json" if report.is_dir() else report)},
        "registered": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        **marks,
    }
    zoo["models"][name] = item
    tmp = registry.with_name(registry.name + ".tmp")
    tmp.write_text(json.dumps(zoo, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, registry)
    return item
