"""What ``hoi-view`` plays back: a motion file's body joints over a scene, for the viewer page.

The motion is an AMASS-style npz (what ``hoi-generate`` writes): read by MOB's AMASS reader,
posed on the embedded mannequin (neutral shape) in the file's world frame (z up, metres), at
most :data:`MAX_PLAYBACK_FPS` (every k-th frame of faster files) and :data:`MAX_PLAYBACK_FRAMES`
frames. The scene is a preset name (:class:`~hoi_controller.serve.scenes.SceneCatalog`), a saved
scene ``.npz`` (:func:`mob_builder.scene.load_scene`), or anything
``mob_builder.scene.load_scene_source`` reads where that loader exists; without one, the
``floor`` preset.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hoi_controller.serve.protocol import ProtocolError, SetScene
from hoi_controller.serve.scenes import SceneCatalog, _source_loader, scene_view
from mob_builder.conventions import BODY_PARENTS, NUM_BODY_JOINTS
from mob_builder.errors import MobError
from mob_builder.scene import SceneError, load_scene

#: Highest playback rate sent to the page (Hz); faster files are decimated.
MAX_PLAYBACK_FPS = 30.0
#: Most frames sent to the page (10 minutes at 30 fps).
MAX_PLAYBACK_FRAMES = 18_000


class PlaybackError(MobError, ValueError):
    """A motion file or scene ``hoi-view`` cannot show; the message names it."""


def playback_scene(scene: str | None):
    """The scene named by ``scene`` (preset, saved ``.npz``, or a scene source), default ``floor``."""
    catalog = SceneCatalog()
    name = scene or "floor"
    if name in catalog.presets():
        try:
            return catalog.resolve(SetScene(type="scene", preset=name))
        except ProtocolError as exc:
            raise PlaybackError(f"scene {name!r}: {exc.message}") from None
    path = Path(name)
    loader = _source_loader()
    try:
        if path.suffix == ".npz" or loader is None:
            return load_scene(path)
        return loader(str(path))
    except (SceneError, MobError) as exc:
        raise PlaybackError(str(exc)) from None


def motion_joints(path: str | Path) -> tuple[np.ndarray, float]:
    """Body joints ``[T, 22, 3]`` float32 (world m) of the AMASS npz at ``path``, and their rate (Hz)."""
    from hoi_controller.starts import mannequin
    from mob_builder.body.base import pose_chunks
    from mob_builder.corpora.amass import AmassAdapter

    path = Path(path)
    if not path.is_file():
        raise PlaybackError(f"{path}: no such motion file")
    try:
        (seq,) = AmassAdapter().read(path, path.parent)
    except MobError as exc:
        raise PlaybackError(str(exc)) from None
    step = max(1, int(round(seq.fps / MAX_PLAYBACK_FPS)))
    if seq.num_frames // step > MAX_PLAYBACK_FRAMES:
        raise PlaybackError(f"{path}: {seq.num_frames // step:,} frames to show; hoi-view plays at most "
                            f"{MAX_PLAYBACK_FRAMES:,}")
    seq = seq.replace(poses=seq.poses[::step], trans=seq.trans[::step])
    joints = np.concatenate([posed.joints[:, :NUM_BODY_JOINTS] for _, posed in pose_chunks(mannequin(), seq)])
    return joints.astype(np.float32), float(seq.fps) / step


def load_playback(motion: str | Path, scene: str | None = None) -> dict:
    """The ``/playback.json`` document: ``name``, ``fps``, ``joints [T][22][3]``, ``joint_parents``
    and ``scene`` (as :func:`~hoi_controller.serve.scenes.scene_view` gives it)."""
    joints, fps = motion_joints(motion)
    view = scene_view(playback_scene(scene))
    return {"name": Path(motion).name, "fps": fps, "joints": np.round(joints.astype(np.float64), 4).tolist(),
            "joint_parents": list(BODY_PARENTS), "scene": view}
