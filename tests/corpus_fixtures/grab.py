"""GRAB fixture: ``<GRAB>/grab/<sid>/<object>_<intent>[_<k>].npz`` as released (otaheri/GRAB
``tools/utils.py`` ``parse_npz``; README tree), every entry a pickled 0-d array: ``body`` /
``lhand`` / ``rhand`` / ``object`` / ``table`` / ``contact`` dicts plus scalar strings and numbers.
Body params are SMPL-X in GRAB's z-up mocap world (metres) at 120 fps; ``fullpose`` [T,165]
carries the full hands (the [T,24] PCA coefficients cannot be computed without the licensed
PCA basis and are written as zeros). Subject s1 has a ``tools/subject_meshes/male/s1_betas.npy``;
subject s3 has none (the adapter then uses zero betas)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.corpus_fixtures import CorpusFixture, Reference, walking_reference

F = np.float32


def references(rng: np.random.Generator) -> list[list[Reference]]:
    a = walking_reference(rng, 120.0, 40, "male", 10)
    b = walking_reference(rng, 120.0, 36, "female", 10)
    b.betas = np.zeros(10)  # s3 ships no betas file: the adapter reads zeros
    return [[a], [b]]


def _npz(path: Path, ref: Reference, sid: str, obj: str, intent: str, fullpose_width: int = 165,
         framerate: float = 120.0, drop: str | None = None) -> Path:
    t = ref.num_frames
    gender = ref.gender
    zeros = lambda *shape: np.zeros(shape, F)  # noqa: E731
    params = {
        "transl": ref.transl.astype(F),
        "global_orient": ref.global_orient.astype(F),
        "body_pose": ref.body_pose.reshape(t, 63).astype(F),
        "jaw_pose": zeros(t, 3), "leye_pose": zeros(t, 3), "reye_pose": zeros(t, 3),
        "left_hand_pose": zeros(t, 24), "right_hand_pose": zeros(t, 24),  # PCA coefficients
        "expression": zeros(t, 10),
        "fullpose": ref.flat(165)[:, :fullpose_width].astype(F),
    }
    if drop:
        del params[drop]
    body = {"params": params, "vtemp": f"tools/subject_meshes/{gender}/{sid}.ply"}

    def hand(side: str, poses: np.ndarray) -> dict:
        return {"params": {"global_orient": zeros(t, 3), "hand_pose": zeros(t, 24), "transl": zeros(t, 3),
                           "fullpose": poses.reshape(t, 45).astype(F)},
                "vtemp": f"tools/subject_meshes/{gender}/{sid}_{side}hand.ply"}

    table_transl = np.tile(np.array([[0.0, 0.5, 0.7]], F), (t, 1))
    obj_dict = {"params": {"transl": ref.transl.astype(F) + F(0.3), "global_orient": zeros(t, 3)},
                "object_mesh": f"tools/object_meshes/contact_meshes/{obj}.ply"}
    table = {"params": {"transl": table_transl, "global_orient": zeros(t, 3)},
             "table_mesh": "tools/object_meshes/contact_meshes/table.ply"}
    contact = {"body": np.zeros((t, 10475), np.int32), "object": np.zeros((t, 64), np.int32)}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, gender=np.array(gender), sbj_id=np.array(sid), obj_name=np.array(obj),
             motion_intent=np.array(intent), framerate=np.array(framerate), n_frames=np.array(t),
             n_comps=np.array(24),
             body=np.array(body, dtype=object), lhand=np.array(hand("l", ref.hand_pose[:, :15]), dtype=object),
             rhand=np.array(hand("r", ref.hand_pose[:, 15:]), dtype=object),
             object=np.array(obj_dict, dtype=object), table=np.array(table, dtype=object),
             contact=np.array(contact, dtype=object))
    return path


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    a = _npz(root / "grab" / "s1" / "apple_lift.npz", refs[0][0], "s1", "apple", "lift")
    betas = root / "tools" / "subject_meshes" / "male" / "s1_betas.npy"
    betas.parent.mkdir(parents=True, exist_ok=True)
    np.save(betas, refs[0][0].betas.astype(F)[None])  # (1, 10)
    b = _npz(root / "grab" / "s3" / "banana_pass_1.npz", refs[1][0], "s3", "banana", "pass")
    return [a, b]


def _bad_ref(seed: int) -> Reference:
    return walking_reference(np.random.default_rng(seed), 120.0, 12, "male", 10)


def _bad_missing_key(root: Path) -> Path:
    return _npz(root / "grab" / "s2" / "cup_lift.npz", _bad_ref(1), "s2", "cup", "lift", drop="transl")


def _bad_shape(root: Path) -> Path:
    return _npz(root / "grab" / "s2" / "mug_pass.npz", _bad_ref(2), "s2", "mug", "pass", fullpose_width=162)


def _bad_rate(root: Path) -> Path:
    return _npz(root / "grab" / "s2" / "hammer_use_1.npz", _bad_ref(3), "s2", "hammer", "use", framerate=0.0)


def _bad_truncated(root: Path) -> Path:
    path = _npz(root / "grab" / "s2" / "torus_offhand.npz", _bad_ref(4), "s2", "torus", "offhand")
    path.write_bytes(path.read_bytes()[:2000])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'transl'"),
    "wrong_shape": (_bad_shape, "must have 165 values per frame"),
    "wrong_rate": (_bad_rate, "framerate must be one positive number"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="grab",
    references=references,
    write=write,
    bad=BAD,
)
