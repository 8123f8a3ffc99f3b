"""``hoi-eval``: the paper's goal-reaching protocol (Table 1) on MOB test sequences.

Clips (:func:`eval_clips`): every test sequence is cut into consecutive 3 s clips (90 frames at
30 FPS, the paper's "about 30k 3-second clips"); a clip's start is its first frame (with the
two 10 FPS steps before it for velocities, clamped at the sequence start), its goal the five
goal joints (root, wrists, feet) of its last frame, its scene the sequence's own occupancy.

Methods, each turned into 10 FPS world joints plus posed body vertices and scored by the same
:func:`hoi_controller.metrics.clip_metrics`:

* ``gt``: the clip itself (3 s). By construction of MOB it scores Suc 100, DT 0, PEN 0;
* ``model``: the controller, ``seconds`` (10) of generation on the rollout engine, all clips of
  a batch at once, each in its own scene, the goal radius at the success radius;
* ``straight-line``: ignores occupancy: replays a standing straight walk (the demo corpus's
  ``walk_straight``, posed once) along the line from the start root to the goal root, then
  stands still. It reaches goals in the open and walks through whatever is in the way;
* baselines (:class:`Baseline`, ``hoi-eval --baseline LABEL=CKPT``, and the zoo's registered
  ablations of a zoo model, :func:`hoi_controller.zoo.ablations_of`): other checkpoints, each
  rolled out exactly as the model (:func:`model_run`, same clips, batches and seeds), a row
  named by its label.

Rows are in the paper's Table 1 order (:func:`row_order`): GT, the baselines, ``w/o
occupancy``, the model, then ``w/o L_pen``, ``w/o L_field``, ``w/o FR``.

Batches are written to ``OUT/batches/<settings>/<row>/`` as they finish, one folder per row (its
label and checkpoint sha256 in the name's hash); a rerun with the same settings skips every
row's finished batches (resumable: adding a baseline computes only its row; a row whose label
or checkpoint changed starts afresh) and every batch seeds its engine from ``(seed, batch)``
(deterministic for a seed, whatever was resumed). Output: ``metrics.json`` (per clip and
aggregate, the stores' content hashes, the checkpoint's sha256), ``table.md`` in the paper's
layout, and plots when matplotlib is installed.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from hoi_controller.metrics import SUCCESS_RADIUS, TABLE_COLUMNS, aggregate, body_penetration, clip_metrics
from mob_builder.canonical.volumes import SceneVolumes
from mob_builder.conventions import CONTROLLER_FPS, GOAL_JOINTS, NUM_POSE_JOINTS, TARGET_FPS
from mob_builder.errors import MobError

#: Clip length (s) and generation time (s) of the paper's protocol.
CLIP_SECONDS = 3.0
GENERATE_SECONDS = 10.0
#: 30 FPS frames per 10 FPS step.
STRIDE = int(round(TARGET_FPS / CONTROLLER_FPS))
#: Methods in table order.
METHODS = ("gt", "model", "straight-line")
METHOD_LABELS = {"gt": "GT", "model": "Ours ({name})", "straight-line": "Straight line (no occupancy)"}
REPORT_FORMAT = 1
#: Most baseline rows one evaluation takes (each loads a controller).
MAX_BASELINES = 16
#: Place of a row in the paper's Table 1 (rows not named here are baselines: rank 1.5, in the
#: order given).
ROW_RANK = {"gt": 0, "straight-line": 1, "w/o occupancy": 2, "model": 3, "w/o L_pen": 4, "w/o L_field": 5,
            "w/o FR": 6}


class EvalError(MobError):
    """An evaluation that cannot run (no test clips, unreadable store or checkpoint, bad out folder)."""


class EvalUsageError(EvalError):
    """Arguments that do not make an evaluation (a malformed or repeated ``--baseline``)."""


@dataclass(frozen=True)
class Baseline:
    """A checkpoint evaluated as a row of its own: ``label`` names the row, ``source`` is a
    checkpoint path or zoo name; ``ablation`` is set (the :data:`hoi_controller.zoo.ABLATIONS`
    label) when the zoo registered it as an ablation of the evaluated model."""

    label: str
    source: str
    ablation: str | None = None


def parse_baseline(text: str) -> Baseline:
    """``LABEL=CKPT`` or ``LABEL=ZOO_NAME`` as a :class:`Baseline`; :class:`EvalUsageError` naming
    the value when there is no ``=``, an empty side, or a label that cannot name a table row."""
    label, sep, source = text.partition("=")
    label, source = label.strip(), source.strip()
    if not sep or not label or not source:
        raise EvalUsageError(f"--baseline {text!r}: expected LABEL=CKPT or LABEL=ZOO_NAME (e.g. 'w/o occupancy=run.pt')")
    if label.lower() in {m.lower() for m in METHODS} | {"gt"}:
        raise EvalUsageError(f"--baseline {text!r}: the label {label!r} is one of the built-in rows")
    if len(label) > 64 or not label.isprintable() or any(c in label for c in "|{}$"):
        raise EvalUsageError(f"--baseline {text!r}: a label is at most 64 printable characters, without "
                             "'|', '{', '}' or '$' (table and plot markup)")
    return Baseline(label, source)


def zoo_ablations(checkpoint: str | None) -> list[Baseline]:
    """The registered ablations of zoo model ``checkpoint`` as baselines (none when it is a
    path, or a name with no ablations)."""
    from hoi_controller import zoo

    if not checkpoint or not zoo.is_zoo_name(str(checkpoint)):
        return []
    return [Baseline(label, name, ablation=label) for label, name in zoo.ablations_of(str(checkpoint))]


def row_order(rows) -> list[str]:
    """``rows`` in the paper's Table 1 order (:data:`ROW_RANK`; other baselines as given)."""
    return sorted(rows, key=lambda r: ROW_RANK.get(r, 1.5))


def _load_baselines(baselines: list[Baseline], device, precision: str = "float32") -> dict[str, object]:
    """label -> policy of every baseline, all loaded before any clip is read; a checkpoint that
    does not load is one :class:`~hoi_controller.policy.PolicyError` naming the label."""
    from hoi_controller.policy import PolicyError, load_policy
    from hoi_controller.zoo import ABLATIONS

    labels = [b.label for b in baselines]
    builtin = [x for x in labels if x in METHODS]
    if builtin:
        raise EvalUsageError(f"baseline label {builtin[0]!r} is one of the built-in rows")
    repeated = sorted({x for x in labels if labels.count(x) > 1})
    if repeated:
        raise EvalUsageError(f"--baseline label {repeated[0]!r} given more than once")
    if len(baselines) > MAX_BASELINES:
        raise EvalUsageError(f"{len(baselines)} baselines: at most {MAX_BASELINES} rows of checkpoints")
    policies = {}
    for b in baselines:
        try:
            policy = load_policy(b.source, device=device or "cpu", precision=precision)
        except PolicyError as exc:
            raise PolicyError(f"--baseline {b.label}={b.source}: {exc}") from None
        if b.ablation is not None:  # the registry's config was checked; the weights' own must agree
            section, key = ABLATIONS[b.ablation]
            if getattr(getattr(policy.config, section), key) is not False:
                raise PolicyError(f"zoo ablation {b.source} ({b.ablation!r}): its weights' config has "
                                  f"{section}.{key} true: not that ablation")
        policies[b.label] = policy
    return policies


def _row_folder(label: str, sha256: str | None) -> str:
    """A row's batch folder name: readable slug plus the hash of label and checkpoint."""
    slug = re.sub(r"[^a-z0-9]+", "-", label.lower()).strip("-")[:32] or "row"
    key = hashlib.sha256(json.dumps({"row": label, "checkpoint_sha256": sha256}).encode()).hexdigest()[:12]
    return f"{slug}-{key}"


@dataclass
class EvalClip:
    """One 3 s test clip: 30 FPS ``joints [F, 22, 3]``, ``poses [F, 52, 3]``, ``trans [F, 3]``
    (world m, the store's frame) of frames ``start .. start + F - 1`` of ``sequence_id``; its
    scene volume (``scene [X, Y, Z]`` bool on ``origin``, ``unit``) and ``foot_rest [4]`` m."""

    store: str
    sequence_id: str
    corpus: str
    start: int
    joints: np.ndarray
    poses: np.ndarray
    trans: np.ndarray
    foot_rest: np.ndarray
    scene: np.ndarray = field(repr=False)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    unit: float = 0.04
    #: joints and body poses ``[2, 22, 3]`` of the two 10 FPS steps before the start (frames
    #: ``start - 6``, ``start - 3``, clamped at 0: a clip at a sequence's start starts still)
    before_joints: np.ndarray | None = None
    before_poses: np.ndarray | None = None

    def agent_start(self):
        """The clip's start as a one-agent :class:`~hoi_controller.starts.AgentStart`."""
        from hoi_controller.starts import AgentStart

        joints = self.before_joints if self.before_joints is not None else np.repeat(self.joints[:1], 2, axis=0)
        poses = self.before_poses if self.before_poses is not None else np.repeat(self.poses[:1, :22], 2, axis=0)
        return AgentStart(self.joints[None, 0], self.poses[None, 0, :22], joints[None, 1], poses[None, 1],
                          joints[None, 0], poses[None, 0], self.foot_rest[None])

    @property
    def name(self) -> str:
        return f"{self.sequence_id}@{self.start}"

    @property
    def goal(self) -> np.ndarray:
        """``[5, 3]`` world m: the goal joints of the clip's last frame."""
        return self.joints[-1, list(GOAL_JOINTS)].astype(np.float64)


def eval_clips(stores: list, split: str = "test", clip_seconds: float = CLIP_SECONDS,
               max_clips: int | None = None) -> list[EvalClip]:
    """The clips of every ``split`` sequence of ``stores`` (paths or open ``MobStore``), in store and id order."""
    from mob_builder.store.reader import MobStore

    frames = int(round(clip_seconds * TARGET_FPS)) + 1
    clips: list[EvalClip] = []
    for path in stores:
        try:
            store = path if isinstance(path, MobStore) else MobStore(str(path))
            path = store.path
            table = store.table
        except MobError as exc:
            raise EvalError(f"{path}: cannot read the store ({exc})") from None
        order = sorted(range(len(table["sequence_id"])), key=lambda k: str(table["sequence_id"][k]))
        for i in order:
            if str(table["split"][i]) != split or int(table["frame_count"][i]) < frames:
                continue
            seq = store.read(str(table["shard"][i]), int(table["row"][i]))
            for start in range(0, seq.joints.shape[0] - frames + 1, frames - 1):
                part = slice(start, start + frames)
                before = [max(start - 2 * STRIDE, 0), max(start - STRIDE, 0)]
                clips.append(EvalClip(
                    store=str(path), sequence_id=str(table["sequence_id"][i]), corpus=str(table["corpus"][i]),
                    start=start, joints=seq.joints[part].astype(np.float64), poses=seq.poses[part],
                    trans=seq.trans[part], foot_rest=np.asarray(seq.row["foot_rest_height"], np.float64),
                    scene=seq.scene, origin=tuple(float(v) for v in seq.grid.origin), unit=float(seq.grid.unit),
                    before_joints=seq.joints[before].astype(np.float64),
                    before_poses=seq.poses[before, :22].astype(np.float64)))
                if max_clips is not None and len(clips) >= max_clips:
                    return clips
    return clips


def clip_volumes(clips: list[EvalClip], device=None) -> SceneVolumes:
    """One scene volume per clip (clips of one sequence share the array)."""
    return SceneVolumes.from_dense([c.scene for c in clips], [c.origin for c in clips], [c.unit for c in clips],
                                   device=device)


def pose_vertices(body, poses: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Posed vertices ``[F, V, 3]`` (m) of ``poses [F, 52 or 22, 3]`` (hands flat when 22) and
    ``trans [F, 3]`` on ``body`` (a :class:`~mob_builder.body.BodyModel`)."""
    from mob_builder.motion import MotionSequence

    full = np.zeros((poses.shape[0], NUM_POSE_JOINTS, 3), np.float32)
    full[:, : poses.shape[1]] = poses
    seq = MotionSequence(poses=np.zeros_like(full[:2]), trans=np.zeros((2, 3), np.float32), betas=np.zeros(0),
                         gender="neutral", fps=CONTROLLER_FPS, family="smplh", source="hoi-eval")
    # generated frames are posed as they are: a poor model's root may jump further than a
    # captured source may (MotionSequence's input checks), and its PEN must still be measured
    seq.poses, seq.trans = full, np.asarray(trans, np.float32)
    return body.pose(seq, 0, full.shape[0]).vertices


# --- the methods: each returns 10 FPS joints [N, S, 22, 3], lengths [N] and penetration [N, S] ---------


@dataclass
class Run:
    """One method's motion of a batch of clips at 10 FPS: ``joints [N, S, 22, 3]`` world m,
    ``lengths [N]`` real steps, ``penetration [N, S]`` solid voxels per step."""

    joints: np.ndarray
    lengths: np.ndarray
    penetration: np.ndarray


def penetration_of(vertices: list[np.ndarray], clips: list[EvalClip], steps: int) -> np.ndarray:
    """``[N, steps]`` body penetration of each clip's posed frames (``vertices[n] [S_n, V, 3]``)."""
    volumes = clip_volumes(clips)
    out = np.zeros((len(clips), steps), np.int64)
    for n, verts in enumerate(vertices):
        index = torch.full((verts.shape[0],), n, dtype=torch.int64)
        out[n, : verts.shape[0]] = body_penetration(torch.from_numpy(np.ascontiguousarray(verts)), volumes,
                                                    index).numpy()
    return out


def ground_truth(clips: list[EvalClip], body) -> Run:
    """The GT clips at 10 FPS (every third frame), posed on ``body``."""
    joints = np.stack([c.joints[::STRIDE] for c in clips])
    vertices = [pose_vertices(body, c.poses[::STRIDE], c.trans[::STRIDE]) for c in clips]
    return Run(joints, np.full(len(clips), joints.shape[1]), penetration_of(vertices, clips, joints.shape[1]))


class StraightLineWalker:
    """The occupancy-blind baseline: one straight walk, posed once, laid along each clip's line.

    The walk is the demo corpus's ``walk_straight`` (seeded, 0.94 m/s) at 10 FPS; for a clip it
    is turned about z so that it heads from the start root to the goal root, moved to start at
    the clip's start root, and cut where it has covered that distance; it then holds its last
    frame to the end of the generation time.
    """

    def __init__(self, body, seconds: float = GENERATE_SECONDS, seed: int = 0) -> None:
        from mob_builder.demo import demo_motion

        arrays = demo_motion("walk_straight", np.random.default_rng(seed), TARGET_FPS, seconds + 1.0)
        poses = arrays["poses"][::STRIDE].reshape(-1, NUM_POSE_JOINTS, 3)
        trans = arrays["trans"][::STRIDE]
        from mob_builder.motion import MotionSequence

        seq = MotionSequence(poses=poses, trans=trans, betas=np.zeros(0), gender="neutral", fps=CONTROLLER_FPS,
                             family="smplh", source="demo:walk_straight")
        posed = body.pose(seq, 0, seq.num_frames)
        root = posed.joints[:, 0].astype(np.float64)
        heading = root[-1, :2] - root[0, :2]
        turn = -math.atan2(heading[1], heading[0])  # walk along +x from the origin
        self.joints = self._place(posed.joints.astype(np.float64), turn, -root[0, :2])
        self.vertices = self._place(posed.vertices.astype(np.float32), turn, -root[0, :2].astype(np.float32))
        self.progress = self.joints[:, 0, 0]  # metres walked along +x, per step
        self.steps = int(round(seconds * CONTROLLER_FPS)) + 1

    @staticmethod
    def _place(points: np.ndarray, angle: float, shift_xy: np.ndarray, after=(0.0, 0.0)) -> np.ndarray:
        out = points.copy()
        out[..., :2] += shift_xy.astype(points.dtype)
        c, s = math.cos(angle), math.sin(angle)
        x, y = out[..., 0].copy(), out[..., 1].copy()
        out[..., 0], out[..., 1] = c * x - s * y + after[0], s * x + c * y + after[1]
        return out

    def frames(self, start_xy: np.ndarray, goal_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(joints [S, 22, 3], vertices [S, V, 3])`` walking from ``start_xy`` to ``goal_xy``."""
        line = np.asarray(goal_xy, np.float64) - np.asarray(start_xy, np.float64)
        distance = float(np.linalg.norm(line))
        walked = int(np.searchsorted(self.progress, distance)) if distance > 0 else 0
        walked = min(walked, len(self.progress) - 1)
        order = np.minimum(np.arange(self.steps), walked)
        angle = math.atan2(line[1], line[0])
        joints = self._place(self.joints[order], angle, np.zeros(2), start_xy)
        vertices = self._place(self.vertices[order], angle, np.zeros(2, np.float32), start_xy)
        return joints, vertices

    def run(self, clips: list[EvalClip]) -> Run:
        joints, vertices = [], []
        for c in clips:
            j, v = self.frames(c.joints[0, 0, :2], c.goal[0, :2])
            joints.append(j)
            vertices.append(v)
        joints = np.stack(joints)
        return Run(joints, np.full(len(clips), joints.shape[1]), penetration_of(vertices, clips, joints.shape[1]))


def model_run(policy, clips: list[EvalClip], body, seconds: float = GENERATE_SECONDS, seed: int = 0,
              device=None, progress: bool = False) -> Run:
    """The controller on all ``clips`` at once (one rollout engine, each clip in its own scene)."""
    from hoi_controller.rollout import RolloutEngine
    from mob_builder.grid import VoxelGrid
    from mob_builder.scene import StaticScene

    engine = RolloutEngine(policy, device=device, seed=seed)
    scenes: dict[str, StaticScene] = {}
    for c in clips:
        scene = scenes.get(c.sequence_id)
        if scene is None:  # clips of one sequence share its scene
            grid = VoxelGrid(c.origin, c.unit, tuple(c.scene.shape))
            scene = scenes[c.sequence_id] = StaticScene(c.scene, grid, name=c.sequence_id)
        ids = engine.add_agents(c.agent_start(), scene)
        engine.set_goal(ids, torch.as_tensor(c.goal[None]), torch.ones(1, 5, dtype=torch.bool), radius=SUCCESS_RADIUS)
    trajectory = engine.run(seconds, progress=progress)
    joints = np.asarray(trajectory.joints, np.float64)
    poses, trans = np.asarray(trajectory.poses), np.asarray(trajectory.trans)
    vertices = [pose_vertices(body, poses[n], trans[n]) for n in range(len(clips))]
    return Run(joints, np.full(len(clips), joints.shape[1]), penetration_of(vertices, clips, joints.shape[1]))


def score(run: Run, clips: list[EvalClip]) -> dict[str, np.ndarray]:
    """:func:`clip_metrics` of ``run`` against the clips' GT at 30 FPS."""
    targets = np.stack([c.goal for c in clips])
    gt = np.stack([c.joints for c in clips])
    return clip_metrics(run.joints, CONTROLLER_FPS, run.lengths, targets, np.ones((len(clips), 5), bool),
                        run.penetration, np.stack([c.foot_rest for c in clips]), gt, TARGET_FPS,
                        np.full(len(clips), gt.shape[1]))


# --- the command ---------------------------------------------------------------------------------


def _json_values(metrics: dict[str, np.ndarray], n: int) -> list[dict]:
    def plain(v):
        v = v.item() if hasattr(v, "item") else v
        return None if isinstance(v, float) and math.isnan(v) else v

    return [{k: plain(v[i]) for k, v in metrics.items()} for i in range(n)]


def evaluate(checkpoint: str | None, stores: list[str], out: Path, split: str = "test", clips: int | None = None,
             batch_size: int = 32, seconds: float = GENERATE_SECONDS, seed: int = 0, device=None,
             methods: tuple[str, ...] = METHODS, body_model: str = "mannequin", model_dir: str | None = None,
             progress: bool = True, plots: bool = True, log=print, baselines: list[Baseline] = (),
             ablations: bool = True, precision: str = "float32") -> dict:
    """Run the protocol and write ``out/metrics.json``, ``out/table.md`` (and plots); the report dict.

    ``baselines``: other checkpoints, each a row rolled out like the model; with ``ablations``
    and a zoo name as ``checkpoint`` (model row on), the zoo's registered ablations of it are
    added (:func:`zoo_ablations`; an explicit baseline of the same label takes its place). Every
    checkpoint is loaded before any clip is read, at ``precision`` (``int8``: CPU inference with
    int8 linear layers, :mod:`hoi_controller.quantize`; its batches are kept apart from float32's)."""
    from tqdm import tqdm

    from mob_builder.body import load_body_model
    from mob_builder.store.summary import content_hash

    out = Path(out)
    methods = tuple(m for m in METHODS if m in methods)
    if "model" in methods and not checkpoint:
        raise EvalError("--checkpoint is needed to evaluate the model (or leave 'model' out of --methods)")
    baselines = list(baselines)
    if ablations and "model" in methods:
        given = {b.label for b in baselines}
        for b in zoo_ablations(checkpoint):
            if b.label in given:
                log(f"{b.label}: the --baseline given replaces the zoo's {b.source}")
            else:
                baselines.append(b)
    policy = None
    if "model" in methods:
        from hoi_controller.policy import load_policy

        policy = load_policy(checkpoint, device=device or "cpu", precision=precision)
    others = _load_baselines(baselines, device, precision)
    from mob_builder.store.reader import MobStore

    opened, store_records = [], []
    for path in stores:  # each store opened once: its table is read once
        try:
            opened.append(MobStore(str(path)))
            store_records.append({"store": str(path), **content_hash(opened[-1])})
        except MobError as exc:
            raise EvalError(f"{path}: cannot read the store ({exc})") from None
    selected = eval_clips(opened, split, max_clips=clips)
    if not selected:
        raise EvalError(f"no {split} clips of {CLIP_SECONDS:g} s in {', '.join(map(str, stores))}")
    body = load_body_model(body_model, model_dir)
    # what every row shares; each row's own identity (label, checkpoint) names its folder below
    settings = {"stores": store_records, "split": split, "clips": len(selected), "batch_size": batch_size,
                "seconds": seconds, "seed": seed, "body_model": body_model, "batches": 2}
    if precision != "float32":  # float32 keeps the key earlier reports' batches were written under
        settings["precision"] = precision
    key = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]
    policies = {**({"model": policy} if policy else {}), **others}
    rows_run = row_order([*methods, *others])
    folders = {}
    for row in rows_run:
        folders[row] = out / "batches" / key / _row_folder(row, policies[row].sha256 if row in policies else None)
        folders[row].mkdir(parents=True, exist_ok=True)
    walker = StraightLineWalker(body, seconds) if "straight-line" in methods else None
    per_method: dict[str, list[dict]] = {m: [] for m in rows_run}
    paths: dict[str, list] = {m: [] for m in rows_run}
    count = math.ceil(len(selected) / batch_size)
    bar = tqdm(total=count * len(rows_run), desc="hoi-eval", unit="batch", disable=not progress)
    for b in range(count):
        part = selected[b * batch_size:(b + 1) * batch_size]
        for row in rows_run:
            done = folders[row] / f"batch-{b:05d}.json"
            saved = _read_batch(done)
            if saved is None:
                if row == "gt":
                    run = ground_truth(part, body)
                elif row == "straight-line":
                    run = walker.run(part)
                else:  # the model and every baseline: the same engine path, clips and seed
                    run = model_run(policies[row], part, body, seconds, seed=seed * 100_003 + b, device=device)
                saved = {"clips": _json_values(score(run, part), len(part)),
                         "paths": [run.joints[n, : run.lengths[n], 0, :2].round(3).tolist()
                                   for n in range(len(part))]}
                tmp = done.with_name(done.name + ".tmp")
                tmp.write_text(json.dumps(saved))
                os.replace(tmp, done)  # a batch is done only once whole
            for clip, values in zip(part, saved["clips"]):
                per_method[row].append({"clip": clip.name, "corpus": clip.corpus, **values})
            paths[row] += saved["paths"]
            bar.update(1)
    bar.close()
    rows = {}
    for method in rows_run:
        table = per_method[method]
        arrays = {k: np.array([np.nan if r[k] is None else r[k] for r in table], dtype=np.float64)
                  for k in ("time", "dt", "fs", "pen", "erp", "start_distance")}
        arrays["reached"] = np.array([bool(r["reached"]) for r in table])
        rows[method] = aggregate(arrays)
        by_corpus = {}
        for corpus in sorted({r["corpus"] for r in table}):
            pick = np.array([r["corpus"] == corpus for r in table])
            by_corpus[corpus] = aggregate({k: v[pick] for k, v in arrays.items()})
        rows[method]["by_corpus"] = by_corpus
    report = {
        "format": REPORT_FORMAT,
        "checkpoint": {"source": str(checkpoint) if checkpoint else None,
                       "sha256": policy.sha256 if policy else None},
        "baselines": {b.label: {"source": b.source, "sha256": others[b.label].sha256, "ablation": b.ablation}
                      for b in baselines},
        "stores": store_records, "split": split, "clips": len(selected), "seed": seed, "seconds": seconds,
        "precision": precision, "protocol": {"clip_seconds": CLIP_SECONDS, "fps": CONTROLLER_FPS, "success_radius_m": SUCCESS_RADIUS},
        "rows": {m: {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in rows[m].items()}
                 for m in rows_run},
        "per_clip": per_method,
    }
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps(report, indent=1))
    os.replace(tmp, out / "metrics.json")
    name = Path(str(checkpoint)).stem if checkpoint else ""
    (out / "table.md").write_text(markdown_table(report, name) + "\n")
    if plots:
        write_plots(report, paths, out, log)
    return report


def _read_batch(path: Path) -> dict | None:
    """A finished batch of one row, or None when it is not there (or not whole: computed again)."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return saved if isinstance(saved, dict) and "clips" in saved and "paths" in saved else None


def markdown_table(report: dict, name: str = "") -> str:
    """The paper's Table 1 layout: one row per method."""
    header = "| Method | " + " | ".join(label for _, label in TABLE_COLUMNS) + " |"
    lines = [header, "|---" * (len(TABLE_COLUMNS) + 1) + "|"]
    for method, row in report["rows"].items():
        cells = ["-" if row.get(k) is None else f"{row[k]:.2f}" for k, _ in TABLE_COLUMNS]
        label = METHOD_LABELS[method].format(name=name or "model") if method in METHOD_LABELS else method
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    for label, b in report.get("baselines", {}).items():
        lines.append(f"{label}: {b['source']} (sha256 {b['sha256'][:12]})" + (
            f", the zoo's {b['ablation']!r} ablation of the model" if b.get("ablation") else "") + ".")
    lines.append(f"{report['clips']} clips of {report['protocol']['clip_seconds']:g} s from the {report['split']} split "
                 f"of {', '.join(Path(s['store']).name for s in report['stores'])}; {report['seconds']:g} s generated; "
                 "DT cm, Time s (successful clips), FS %, PEN voxels per frame, ERP m."
                 + (f" Checkpoints run in {report['precision']}." if report.get("precision", "float32") != "float32" else ""))
    return "\n".join(lines)


def write_plots(report: dict, paths: dict[str, list], out: Path, log=print) -> list[Path]:
    """success.png (success against start-to-goal distance), corpora.png (Suc per corpus),
    paths.png (a few top-down root paths). Skipped with a note when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("plots skipped: matplotlib is not installed (pip install matplotlib)")
        return []
    written = []
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for method, rows in report["per_clip"].items():
        d = np.array([r["start_distance"] for r in rows])
        ok = np.array([bool(r["reached"]) for r in rows], float)
        edges = np.linspace(0.0, max(float(d.max()), 0.5) + 1e-6, 6)
        which = np.clip(np.digitize(d, edges) - 1, 0, len(edges) - 2)
        rate = [ok[which == i].mean() * 100 if (which == i).any() else np.nan for i in range(len(edges) - 1)]
        ax.plot((edges[:-1] + edges[1:]) / 2, rate, marker="o", label=method)
    ax.set_xlabel("start-to-goal distance (m)")
    ax.set_ylabel("Suc %")
    written.append(_save(fig, ax, out / "success.png"))
    fig, ax = plt.subplots(figsize=(5, 3.5))
    corpora = sorted({c for row in report["rows"].values() for c in row["by_corpus"]})
    width = 0.8 / max(len(report["rows"]), 1)
    for k, (method, row) in enumerate(report["rows"].items()):
        ax.bar(np.arange(len(corpora)) + k * width, [row["by_corpus"].get(c, {}).get("suc") or 0 for c in corpora],
               width, label=method)
    ax.set_xticks(np.arange(len(corpora)) + 0.4 - width / 2, corpora)
    ax.set_ylabel("Suc %")
    written.append(_save(fig, ax, out / "corpora.png"))
    fig, ax = plt.subplots(figsize=(5, 5))
    for method, tracks in paths.items():
        for n, track in enumerate(tracks[:4]):
            xy = np.asarray(track)
            ax.plot(xy[:, 0], xy[:, 1], label=method if n == 0 else None)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    written.append(_save(fig, ax, out / "paths.png"))
    return written


def _save(fig, ax, path: Path) -> Path:
    """Legend, layout, ``path`` written (100 dpi) and the figure closed; returns ``path``."""
    import matplotlib.pyplot as plt

    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --- the dynamic scene: walking through the revolving door ----------------------------------------

#: Agents start this far before the door's axis (m, on -y, facing +y) and aim as far past it.
DOOR_APPROACH = 3.0
#: An agent has passed once its root is this far past the axis (m): beyond the doors' 1.5 m radius.
DOOR_PASSED = 1.8
#: A step is a collision when the body holds at least this many solid voxels (a graze of the
#: floor by generated feet is not a collision with a door).
COLLISION_VOXELS = 10


def dynamic_eval(policy, scene_source: str = "revolving-door", agents: int = 4, seconds: float = 20.0,
                 seed: int = 0, device=None, body=None, progress: bool = False) -> dict:
    """Pass-through rate, collisions per second and time to pass for ``agents`` walking through a
    dynamic scene (the paper's revolving door by default: radius 1.5 m, three 35 cm doors,
    15 deg/s), all at once on one engine.

    The agents stand spread over ``x in [-0.9, 0.9]`` m at ``y = -DOOR_APPROACH`` facing +y; the goal
    is their root ``DOOR_APPROACH`` m past the axis. Collisions use the same body-vertex count as
    PEN (:func:`~hoi_controller.metrics.body_penetration`) against the scene at each step's time.
    A collision is counted when it starts (a step colliding after one that did not).
    Returns ``{"scene", "unit" (m: collisions count voxels of it), "agents", "seconds", "pass_rate" (%),
    "collisions_per_s", "time_to_pass" (s, mean over agents that passed; None if none), "per_agent": [...]}``.
    """
    from hoi_controller.rollout import RolloutEngine
    from hoi_controller.starts import standing_start
    from mob_builder.body import load_body_model
    from mob_builder.scene import load_scene_source

    body = body or load_body_model("mannequin")
    scene = load_scene_source(scene_source)
    xs = np.linspace(-0.9, 0.9, agents) if agents > 1 else np.zeros(1)
    start = standing_start(np.stack([xs, np.full(agents, -DOOR_APPROACH), np.zeros(agents)], axis=1), math.pi / 2)
    engine = RolloutEngine(policy, device=device, seed=seed)
    ids = engine.add_agents(start, scene)
    targets = np.zeros((agents, 5, 3))
    targets[:, 0] = np.stack([xs, np.full(agents, DOOR_APPROACH), start.joints[:, 0, 2].numpy()], axis=1)
    mask = np.zeros((agents, 5), bool)
    mask[:, 0] = True
    engine.set_goal(ids, torch.as_tensor(targets), torch.as_tensor(mask), radius=SUCCESS_RADIUS)
    trajectory = engine.run(seconds, progress=progress)
    joints = np.asarray(trajectory.joints)
    poses, trans, times = np.asarray(trajectory.poses), np.asarray(trajectory.trans), np.asarray(trajectory.t)
    steps = joints.shape[1]
    collisions = np.zeros((agents, steps), bool)
    posed = [pose_vertices(body, poses[n], trans[n]) for n in range(agents)]
    for s in range(steps):
        volumes = scene.occupancy_at(float(times[0, s]))
        verts = torch.from_numpy(np.ascontiguousarray(np.stack([p[s] for p in posed])))
        counts = body_penetration(verts, volumes, torch.zeros(agents, dtype=torch.int64))
        collisions[:, s] = counts.numpy() >= COLLISION_VOXELS
    past = joints[:, :, 0, 1] > DOOR_PASSED
    passed = past.any(axis=1)
    first = np.where(passed, past.argmax(axis=1), -1)
    per_agent = [{"x": float(xs[n]), "passed": bool(passed[n]),
                  "time_to_pass": float(first[n] / CONTROLLER_FPS) if passed[n] else None,
                  "collision_steps": int(collisions[n].sum())} for n in range(agents)]
    duration = (steps - 1) / CONTROLLER_FPS
    onsets = collisions[:, 1:] & ~collisions[:, :-1]  # a collision is counted once, when it starts
    return {"scene": scene_source, "unit": float(scene.unit), "agents": agents, "seconds": duration,
            "pass_rate": 100.0 * float(passed.mean()),
            "collisions_per_s": float(onsets.sum() / agents / duration) if duration > 0 else 0.0,
            "time_to_pass": float(np.mean([a["time_to_pass"] for a in per_agent if a["passed"]])) if passed.any()
            else None,
            "per_agent": per_agent}
