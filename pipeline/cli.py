"""``mob-builder``: build, check and inspect MOB stores (the console entry point).

It lives in ``pipeline`` because ``ingest``, ``build`` and ``windows`` run on the pipeline;
``mob_builder`` never imports ``pipeline``. Run it as ``mob-builder`` or ``python -m pipeline.cli``.
"""

from __future__ import annotations

import json
import os
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from mob_builder.conventions import (
    DEFAULT_PADDING,
    DEFAULT_SHARD_SIZE,
    DEFAULT_UNIT,
    MAX_SEQUENCE_SECONDS,
    TARGET_FPS,
)
from mob_builder.errors import MobError, StoreBusyError, StoreWriteError
from mob_builder.splits import DEFAULT_TEST_FRACTION
from mob_builder.store.lock import DEFAULT_LOCK_TIMEOUT

#: Exit status of a usage error: bad arguments, or a file or folder named on the command line that
#: is missing or unusable (no such folder, a bad manifest, a path that is not a MOB store).
USAGE_ERROR = 2
#: Exit status of a run that failed: validation found errors, a windows build failed, or the store
#: is held by another writer or cannot be written (full disk, read-only...).
RUN_FAILED = 1
#: ``ingest`` and ``build`` exit with the number of failed sources, at most this.
MAX_FAILED_EXIT = 100

EXIT_CODES = f"""Exit status:
  0   success
  1   the run failed: validate found errors, a windows build failed,
      or the store is busy (another writer) or cannot be written
  2   usage error: bad arguments, or a file or folder named on the
      command line is missing or unusable (no such folder, a bad
      manifest, not a MOB store)
  N   ingest and build: N sources failed (at most {MAX_FAILED_EXIT}; listed by
      `mob-builder info STORE --failures`): there, 1 and 2 can also
      mean one or two failed sources"""

app = typer.Typer(
    help="Build MOB (Motion Occupancy Base) stores: motion corpora -> (motion, scene occupancy) pairs "
         f"in Zarr v3. World frame: z up, metres, {TARGET_FPS:g} FPS; occupancy True = solid scene.",
    epilog=EXIT_CODES,
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    add_completion=False,
)


class BodyModelName(str, Enum):
    mannequin = "mannequin"
    smplx = "smplx"


MAX_SECONDS_HELP = ("Longest sequence ingested, in seconds at its source rate; a longer one fails before it is "
                    "posed (rerun with a larger value and --retry-failed to take it). 0 = no limit.")


def _fail(exc: Exception, code: int = USAGE_ERROR) -> typer.Exit:
    typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
    return typer.Exit(code)


def _open_store(store: str, storage_options: dict | None = None):
    """The store named on the command line, or a usage error (exit 2) naming it."""
    from mob_builder.store.reader import MobStore

    try:
        return MobStore(store, storage_options)
    except MobError as exc:
        raise _fail(exc) from None


def _location(store: str, options: list[str] | None) -> tuple[str, dict | None]:
    """A STORE / --out argument and its --storage-option pairs, checked: (location, options), or a
    usage error (exit 2) for an unknown URL protocol or a malformed option."""
    from mob_builder.store.location import parse_storage_options, store_location

    try:
        return store_location(store), parse_storage_options(options) or None
    except MobError as exc:
        raise _fail(exc) from None


LockTimeout = Annotated[float, typer.Option(
    help="Seconds to wait while another writer holds the store's lock, showing who; 0 = refuse at once.")]
StorageOption = Annotated[list[str] | None, typer.Option(
    "--storage-option", metavar="KEY=VALUE",
    help="fsspec option of a store given as a URL (repeatable; values as JSON where they parse, dotted keys nest: "
         "client_kwargs.endpoint_url=http://host:9000, key=..., secret=...). Never printed or recorded.")]
STORE_HELP = "a local path or an fsspec URL (file:///..., s3://bucket/mob.zarr, memory://mob.zarr)"


@app.command()
def ingest(
    source_dir: Annotated[Path, typer.Argument(help="Folder of one corpus's files, e.g. amass/ (searched recursively).")],
    corpus: Annotated[str | None, typer.Option(help="Corpus adapter; default: taken from the folder name.")] = None,
    out: Annotated[str, typer.Option(help=f"Store to create or extend: {STORE_HELP}.")] = "mob.zarr",
    workers: Annotated[int, typer.Option(help="LocalCluster worker processes; 0 = run in this process.")] = 2,
    scheduler: Annotated[str | None, typer.Option(help="Address of a running dask scheduler (tcp://host:8786) to use instead of a LocalCluster; workers must see the same paths.")] = None,
    unit: Annotated[float, typer.Option(help="Voxel edge in metres.")] = DEFAULT_UNIT,
    padding: Annotated[float, typer.Option(help="Free margin around the body's bounding box, metres.")] = DEFAULT_PADDING,
    body_model: Annotated[BodyModelName, typer.Option(help="mannequin: embedded, no files; smplx: real SMPL/SMPL-H/SMPL-X from --model-dir.")] = BodyModelName.mannequin,
    model_dir: Annotated[Path | None, typer.Option(help="Folder with SMPL/SMPL-H/SMPL-X model files (for --body-model smplx).", envvar="SMPL_MODEL_DIR")] = None,
    shard_size: Annotated[int, typer.Option(help="At most this many source files per shard.")] = DEFAULT_SHARD_SIZE,
    mirror: Annotated[bool | None, typer.Option("--mirror/--no-mirror", help="Also store mirrored copies; default: the corpus's paper setting (all but AMASS).")] = None,
    test_fraction: Annotated[float, typer.Option(help="Fraction of captures held out as the test split.")] = DEFAULT_TEST_FRACTION,
    retry_failed: Annotated[bool, typer.Option(help="Retry sources that failed in an earlier run.")] = False,
    limit: Annotated[int | None, typer.Option(help="Only the first N source files (smoke runs).")] = None,
    source_up: Annotated[str | None, typer.Option(help="Generic adapters (smplx_dict): up axis of the files, z or y.")] = None,
    source_fps: Annotated[float | None, typer.Option(help="Generic adapters (smplx_dict): frame rate of files that store none.")] = None,
    max_seconds: Annotated[float, typer.Option(help=MAX_SECONDS_HELP)] = MAX_SEQUENCE_SECONDS,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
    lock_timeout: LockTimeout = DEFAULT_LOCK_TIMEOUT,
    storage_option: StorageOption = None,
) -> None:
    """Ingest one corpus folder into a store. Resumable: rerunning skips sources already stored.

    Exit status: 0 when every source was ingested or skipped; otherwise the number of failed
    sources (at most 100); 2 for a usage error; 1 with one message when the store is held by
    another writer or cannot be written (full disk, read-only...: no source is blamed).
    Failures are listed in the store's build report (`mob-builder info STORE --failures`).
    """
    from mob_builder.record import VoxelSpec
    from pipeline.ingest import ingest as run_ingest
    from pipeline.options import BuildOptions

    out, storage_options = _location(out, storage_option)
    try:
        options = BuildOptions(
            spec=VoxelSpec(unit=unit, padding=padding), body_model=body_model.value,
            model_dir=str(model_dir) if model_dir else None, shard_size=shard_size, test_fraction=test_fraction,
            mirror=mirror, max_seconds=max_seconds if max_seconds > 0 else None, retry_failed=retry_failed,
            lock_timeout=lock_timeout, workers=workers, scheduler=scheduler, progress=progress,
            storage_options=storage_options)
        corpus_options = {k: v for k, v in (("up", source_up), ("fps", source_fps)) if v is not None}
        summary = run_ingest(source_dir, out, corpus, options, limit=limit, corpus_options=corpus_options)
    except (StoreBusyError, StoreWriteError) as exc:
        raise _fail(exc, RUN_FAILED) from None
    except MobError as exc:
        raise _fail(exc) from None
    typer.echo(
        f"{summary.corpus}: {summary.files} files, {summary.already} already in store, "
        f"{summary.ingested_files} ingested ({summary.sequences} sequences, {summary.frames} frames), "
        f"{len(summary.skipped)} skipped, {len(summary.failed)} failed in {summary.seconds:.1f} s -> {summary.store}"
    )
    for item in summary.skipped:
        typer.echo(f"  skipped {item['source_id']}: {item['reason']}")
    for item in summary.failed:
        typer.secho(f"  FAILED {item['source_id']}: {item['reason']}", fg=typer.colors.RED, err=True)
    raise typer.Exit(min(len(summary.failed), MAX_FAILED_EXIT))


@app.command()
def build(
    manifest: Annotated[Path, typer.Argument(help="Build manifest, e.g. manifests/mob.yaml.")],
    data_root: Annotated[Path, typer.Option(help="Folder holding the corpora at the manifest's relative paths.", envvar="MOB_DATA_ROOT")],
    out: Annotated[str | None, typer.Option(help=f"Store to create or extend ({STORE_HELP}); default: the manifest's 'store'.")] = None,
    only: Annotated[str | None, typer.Option(help="Comma-separated corpora to build (default: all in the manifest).")] = None,
    workers: Annotated[int, typer.Option(help="LocalCluster worker processes; 0 = run in this process.")] = 2,
    scheduler: Annotated[str | None, typer.Option(help="Address of a running dask scheduler.")] = None,
    body_model: Annotated[BodyModelName | None, typer.Option(help="Override the manifest's body model.")] = None,
    model_dir: Annotated[Path | None, typer.Option(help="SMPL/SMPL-H/SMPL-X model folder (for smplx).", envvar="SMPL_MODEL_DIR")] = None,
    shard_size: Annotated[int, typer.Option(help="At most this many source files per shard.")] = DEFAULT_SHARD_SIZE,
    retry_failed: Annotated[bool, typer.Option(help="Retry sources that failed in an earlier run.")] = False,
    max_seconds: Annotated[float, typer.Option(help=MAX_SECONDS_HELP)] = MAX_SEQUENCE_SECONDS,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
    lock_timeout: LockTimeout = DEFAULT_LOCK_TIMEOUT,
    storage_option: StorageOption = None,
) -> None:
    """Build every corpus of a manifest found under --data-root into one store (resumable).

    Missing corpora are skipped and reported. Ends with a table per corpus: sources found,
    ingested, failed, mirrored copies, sequences, frames and hours stored, and the paper's count.
    Exit status: the number of failed sources (at most 100), 2 for a usage error, 1 when the
    store is held by another writer or cannot be written.
    """
    from pipeline.build import build as run_build
    from pipeline.build import format_build_table
    from pipeline.options import BuildOptions

    storage_options = None
    if out is not None:
        out, storage_options = _location(out, storage_option)
    try:
        options = BuildOptions(
            body_model=body_model.value if body_model else None, model_dir=str(model_dir) if model_dir else None,
            shard_size=shard_size, max_seconds=max_seconds if max_seconds > 0 else None, retry_failed=retry_failed,
            lock_timeout=lock_timeout, workers=workers, scheduler=scheduler, progress=progress,
            storage_options=storage_options)
        summary = run_build(manifest, data_root, out, options, only=only.split(",") if only else None)
    except (StoreBusyError, StoreWriteError) as exc:
        raise _fail(exc, RUN_FAILED) from None
    except MobError as exc:
        raise _fail(exc) from None
    typer.echo(format_build_table(summary))
    raise typer.Exit(min(summary.failed, MAX_FAILED_EXIT))


@app.command()
def corpora() -> None:
    """List the registered corpus adapters with their formats and manifest status."""
    from mob_builder.corpora import get_corpus, list_corpora
    from mob_builder.manifest import MANIFEST_DIR, load_corpus_manifest

    typer.echo(f"| {'corpus':<10} | {'family':<6} | {'fps':<22} | {'up':<6} | {'mirror':<6} | {'paper':>6} | manifest |")
    typer.echo(f"|{'-' * 12}|{'-' * 8}|{'-' * 24}|{'-' * 8}|{'-' * 8}|{'-' * 8}|----------|")
    generic = []
    for name in list_corpora():
        adapter = get_corpus(name)
        if not adapter.paper_corpus:
            generic.append(name)
            continue
        path = MANIFEST_DIR / "corpora" / f"{name}.yaml"
        try:
            manifest = load_corpus_manifest(path)
            status, expected, fps = "ok", str(manifest.expected_sequences), str(manifest.native_fps)
        except MobError as exc:
            status, expected, fps = f"ERROR: {exc}", "?", str(adapter.native_fps or "per file")
        fps = fps if len(fps) <= 22 else fps[:19] + "..."
        typer.echo(f"| {name:<10} | {adapter.family:<6} | {fps:<22} | {adapter.up_axis:<6} | "
                   f"{'yes' if adapter.mirror else 'no':<6} | {expected:>6} | {status} |")
    typer.echo(f"{len(list_corpora()) - len(generic)} corpora"
               + (f"; generic format adapters (no manifest, not in the paper's build): {', '.join(generic)}"
                  if generic else ""))


@app.command()
def windows(
    store: Annotated[str, typer.Argument(help=f"Store whose shards get training windows: {STORE_HELP}.")],
    workers: Annotated[int, typer.Option(help="LocalCluster worker processes; 0 = run in this process.")] = 2,
    scheduler: Annotated[str | None, typer.Option(help="Address of a running dask scheduler.")] = None,
    soft_contacts: Annotated[bool, typer.Option(help="Foot contacts 1 below 5 cm, 0.5 below 10 cm (authors' code) instead of 0/1.")] = False,
    force: Annotated[bool, typer.Option(help="Rebuild windows that already exist.")] = False,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
    lock_timeout: LockTimeout = DEFAULT_LOCK_TIMEOUT,
    storage_option: StorageOption = None,
) -> None:
    """Add controller training windows (features at 10 FPS, all three phases, and ground-truth
    canonical occupancy) to every shard, then the store's normalisation statistics. Resumable.

    Exit status: 0 when done; 1 when a shard's windows fail or the store is busy or cannot be
    written; 2 for a usage error (a STORE that is not a readable MOB store)."""
    from pipeline.windows import build_windows

    store, storage_options = _location(store, storage_option)
    _open_store(store, storage_options)
    try:
        summary = build_windows(store, workers=workers, scheduler=scheduler, soft_contacts=soft_contacts,
                                force=force, progress=progress, lock_timeout=lock_timeout,
                                storage_options=storage_options)
    except MobError as exc:
        raise _fail(exc, RUN_FAILED) from None
    removed = f", removed {len(summary.removed)} leftover groups of an interrupted run" if summary.removed else ""
    typer.echo(f"{store}: {summary.shards} shards, {summary.already} already had windows, {summary.built} built "
               f"({summary.windows} windows){removed} in {summary.seconds:.1f} s")


@app.command()
def validate(
    store: Annotated[str, typer.Argument(help=f"Store to check: {STORE_HELP}.")],
    quick: Annotated[bool, typer.Option(help="Skip unpacking volumes (structure checks only).")] = False,
    storage_option: StorageOption = None,
) -> None:
    """Check every schema invariant of a store (schema v1 or v2); exit 1 with the problems listed if
    any fails (a folder that is not a MOB store included), 2 when STORE does not exist."""
    from mob_builder.store.location import is_url
    from mob_builder.store.validate import validate_store

    location, storage_options = _location(store, storage_option)
    if not is_url(location) and not Path(location).exists():
        raise _fail(MobError(f"{store}: no such store"))
    problems = validate_store(location, deep=not quick, storage_options=storage_options)
    errors = [p for p in problems if p.level == "error"]
    for problem in problems:
        typer.secho(str(problem), fg=typer.colors.RED if problem.level == "error" else typer.colors.YELLOW, err=True)
    if errors:
        typer.secho(f"{store}: INVALID ({len(errors)} errors)", fg=typer.colors.RED, err=True)
        raise typer.Exit(RUN_FAILED)
    typer.echo(f"{store}: valid MOB store")


@app.command()
def repair(
    store: Annotated[str, typer.Argument(help=f"Store to repair: {STORE_HELP}.")],
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Only list what would be dropped.")] = False,
    lock_timeout: LockTimeout = DEFAULT_LOCK_TIMEOUT,
    storage_option: StorageOption = None,
) -> None:
    """Drop committed shards that are missing or cannot be read, listing the sequences lost, so the
    store validates and `ingest` can extend it again (a rerun re-ingests the lost sources).

    Shards whose motion reads but whose windows do not keep their motion and lose their windows.
    Exit status: 0 when the store was repaired or needed nothing; 1 when another writer holds the
    store or writing fails; 2 for a usage error.
    """
    from mob_builder.store.repair import format_repair, repair_store

    store, storage_options = _location(store, storage_option)
    try:
        result = repair_store(store, dry_run=dry_run, lock_timeout=lock_timeout, storage_options=storage_options)
    except (StoreBusyError, StoreWriteError) as exc:
        raise _fail(exc, RUN_FAILED) from None
    except MobError as exc:
        raise _fail(exc) from None
    typer.echo(format_repair(result))


@app.command()
def info(
    store: Annotated[str, typer.Argument(help=f"Store to summarise: {STORE_HELP}.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    failures: Annotated[bool, typer.Option(help="List every failed source with its reason.")] = False,
    storage_option: StorageOption = None,
) -> None:
    """Summarise a store: sequences, frames, hours, volumes, splits and the build report."""
    from mob_builder.store.summary import format_summary, summarize

    store, storage_options = _location(store, storage_option)
    try:
        summary = summarize(store, storage_options)
    except MobError as exc:
        raise _fail(exc) from None
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
    else:
        typer.echo(format_summary(summary, failures=failures))


@app.command()
def render(
    store: Annotated[str, typer.Argument(help=f"Store to read: {STORE_HELP}.")],
    sequence: Annotated[str | None, typer.Option(help="Sequence id (see `info --json`); default: the first.")] = None,
    out: Annotated[Path, typer.Option(help="PNG to write.")] = Path("sequence.png"),
) -> None:
    """Draw one sequence's free space from above and from the side, with its pelvis and feet paths."""
    from mob_builder.render import render_sequence
    from mob_builder.store.reader import MobStore

    try:
        reader = MobStore(store)
        if not len(reader):
            raise MobError(f"{store}: the store holds no sequences")
        shard, row = reader.find(sequence) if sequence else (reader.shard_names[0], 0)
        path = render_sequence(reader.read(shard, row), out)
    except MobError as exc:
        raise _fail(exc) from None
    typer.echo(f"wrote {path}")


@app.command()
def upgrade(
    store: Annotated[str, typer.Argument(help=f"Store to upgrade in place: {STORE_HELP}.")],
    lock_timeout: LockTimeout = DEFAULT_LOCK_TIMEOUT,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
    storage_option: StorageOption = None,
) -> None:
    """Rewrite a schema v1 store as schema v2 (text columns in core Zarr v3 types, readable by every
    Zarr v3 implementation), shard by shard; resumable, under the writer lock. Readers take both
    versions at every point of the run.

    Exit status: 0 when the store is v2; 1 when another writer holds the store or writing fails;
    2 for a usage error (not a MOB store)."""
    from mob_builder.store.upgrade import format_upgrade, upgrade_store

    store, storage_options = _location(store, storage_option)
    _open_store(store, storage_options)
    try:
        result = upgrade_store(store, lock_timeout=lock_timeout, storage_options=storage_options, progress=progress)
    except MobError as exc:
        raise _fail(exc, RUN_FAILED) from None
    typer.echo(format_upgrade(result))


@app.command()
def schema() -> None:
    """Print the store schema (arrays of a shard), the windows layout and the feature table (Markdown)."""
    from mob_builder.canonical.features import FEATURE_LAYOUT_VERSION, feature_table
    from mob_builder.store.schema import SCHEMA_VERSION, schema_table, windows_table

    typer.echo(f"### Shard arrays (schema v{SCHEMA_VERSION})\n\n{schema_table()}\n")
    typer.echo(f"### Windows (`windows/` of each shard, `stats/` of the store)\n\n{windows_table()}\n")
    typer.echo(f"### Features (layout v{FEATURE_LAYOUT_VERSION})\n\n{feature_table()}")


scene_app = typer.Typer(
    help="Scenes for the controller: meshes, rooms, scans, YAML scenes with moving parts and presets "
         "(revolving-door, sliding-obstacle) as occupancy volumes (world z up, metres, True = solid).",
    no_args_is_help=True,
)
app.add_typer(scene_app, name="scene")

SCENE_SOURCE_HELP = ("A mesh (obj, glb/gltf, ply, stl, off), a point cloud (ply, npz with 'points'), a YAML scene, "
                     "a saved scene (.npz) or a preset name (revolving-door, sliding-obstacle).")


class UpAxis(str, Enum):
    z = "z"
    y = "y"


class LengthUnits(str, Enum):
    m = "m"
    cm = "cm"
    mm = "mm"


def _scene_source(source: str, unit: float | None, up: UpAxis, units: LengthUnits, floor: str | None, max_voxels: int):
    from mob_builder.scene import load_scene_source

    return load_scene_source(source, unit=unit, up=up.value, units=units.value, floor=floor, max_voxels=max_voxels)


@scene_app.command("voxelize")
def scene_voxelize(
    source: Annotated[str, typer.Argument(help=SCENE_SOURCE_HELP)],
    out: Annotated[Path, typer.Option(help="Scene file to write (.npz; loads without the source files).")],
    unit: Annotated[float | None, typer.Option(help="Voxel edge in metres (default: a YAML scene's or preset's own "
                                                    "unit, else 0.04; given, it overrides theirs).")] = None,
    up: Annotated[UpAxis, typer.Option(help="Up axis of the source file.")] = UpAxis.z,
    units: Annotated[LengthUnits, typer.Option(help="Length unit of the source file.")] = LengthUnits.m,
    floor: Annotated[str | None, typer.Option(help="'auto' (detect the floor surface), 'none', or a height z in "
                                                   "metres: everything below it is solid. Default: none for "
                                                   "meshes, auto for scans, the YAML file's own.")] = None,
    max_voxels: Annotated[int, typer.Option(help="Refuse a scene volume over this many voxels.")] = 512 * 1024 * 1024,
) -> None:
    """Voxelize a scene source and save it (static scenes as one volume, dynamic ones with their moving parts)."""
    import time

    from mob_builder.scene import SceneError

    start = time.perf_counter()
    try:
        scene = _scene_source(source, unit, up, units, floor, max_voxels)
        path = scene.save(out)
    except (SceneError, MobError) as exc:
        raise _fail(exc) from None
    volume, grid = scene.grid_at(0.0)
    moving = f", {len(scene.parts)} moving parts" if scene.dynamic else ""
    typer.echo(f"wrote {path}: {' x '.join(map(str, grid.shape))} voxels at {grid.unit:g} m, origin "
               f"{[round(v, 4) for v in grid.origin]}, {int(volume.sum()):,} solid{moving} "
               f"({time.perf_counter() - start:.1f} s)")


@scene_app.command("render")
def scene_render(
    source: Annotated[str, typer.Argument(help=SCENE_SOURCE_HELP)],
    out: Annotated[Path, typer.Option(help="PNG to write.")] = Path("scene.png"),
    t: Annotated[float, typer.Option("--t", help="Time in seconds (where the moving parts are).")] = 0.0,
    unit: Annotated[float | None, typer.Option(help="Voxel edge in metres when the source is not a saved scene "
                                                    "(default as for voxelize).")] = None,
    up: Annotated[UpAxis, typer.Option(help="Up axis of the source file.")] = UpAxis.z,
    units: Annotated[LengthUnits, typer.Option(help="Length unit of the source file.")] = LengthUnits.m,
    floor: Annotated[str | None, typer.Option(help="'auto', 'none' or a height in metres (see voxelize).")] = None,
    max_voxels: Annotated[int, typer.Option(help="Refuse a scene volume over this many voxels.")] = 512 * 1024 * 1024,
) -> None:
    """Draw a scene from above (height of solid) and from the side, moving parts at time --t."""
    from mob_builder.scene import SceneError
    from mob_builder.scene.render import render_scene

    try:
        path = render_scene(_scene_source(source, unit, up, units, floor, max_voxels), out, t=t)
    except (SceneError, MobError) as exc:
        raise _fail(exc) from None
    typer.echo(f"wrote {path}")


@app.command("demo-corpus")
def demo_corpus(
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the demo corpus into (AMASS layout).")],
    n: Annotated[int, typer.Option(help="Number of motion files.")] = 24,
    seed: Annotated[int, typer.Option(help="Random seed; the same seed gives the same files.")] = 0,
) -> None:
    """Write a deterministic demo corpus of plausible motions in AMASS's exact npz format."""
    from mob_builder import __version__
    from mob_builder.demo import write_demo_corpus

    marker = out_dir / "demo_corpus.json"
    recipe = {"n": n, "seed": seed, "builder_version": __version__}
    if marker.is_file() and json.loads(marker.read_text()) == recipe:
        typer.echo(f"{out_dir}: demo corpus (n={n}, seed={seed}) already present")
        return
    paths = write_demo_corpus(out_dir, n=n, seed=seed)
    marker.write_text(json.dumps(recipe))
    typer.echo(f"wrote {len(paths)} motion files to {out_dir}")


def main() -> None:  # pragma: no cover - console entry point
    os.environ.setdefault("PYTHONWARNINGS", "ignore::UserWarning")
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
