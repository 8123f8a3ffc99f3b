"""What makes up a source: discovery of folder sources and the content hash that keys resuming.

``source_sha256`` is the key a store is resumed by: ``ingest`` skips every source whose hash is
already stored. The pinned hashes below were computed with the adapters as they were before
``CorpusAdapter.member_glob`` existed (per-adapter ``discover``/``source_files``); if one changes,
every store written before would re-ingest every per-frame corpus (PROX-D, EgoBody, BEHAVE) from
scratch, so a change here is a store-format change, not a refactor. The trees use literal bytes
(no pickles) so the hashes depend only on names and contents, not on library versions.
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from mob_builder.corpora import CorpusAdapter, file_sha256, get_corpus

PROXD = {
    "PROXD/N0Sofa_00145_01/results/s001_frame_00001__00.00.00.029/000.pkl": b"fit of frame 1",
    "PROXD/N0Sofa_00145_01/results/s001_frame_00002__00.00.00.062/000.pkl": b"fit of frame 2",
    "PROXD/N0Sofa_00145_01/meshes/s001_frame_00001__00.00.00.029/000.ply": b"a mesh",  # not a member
    "PROXD/N0Sofa_00145_01/results/s001_frame_00002__00.00.00.062/notes.txt": b"not a fit",
    "PROXD/Empty_00001_01/meshes/x/000.ply": b"no fits here",  # no members: not a source
}
EGOBODY = {
    "smplx_interactee_train/recording_20210911_S03_S08_01/body_idx_1/results/frame_02010/000.pkl": b"fit a",
    "smplx_interactee_train/recording_20210911_S03_S08_01/body_idx_1/results/frame_02011/000.pkl": b"fit b",
    "smplx_interactee_train/recording_20210911_S03_S08_01/body_idx_1/results/frame_02011/mesh.ply": b"m",
    # matches the glob but not smplx_<role>[_<split>]: not a source
    "smplx_interactee_old/recording_20210911_S03_S08_01/body_idx_1/results/frame_02010/000.pkl": b"decoy",
}
BEHAVE = {
    "behave-30fps-params-v1/Date01_Sub01_box/smpl_fit_all.npz": b"npz bytes",
    "sequences/Date01_Sub01_box/t0003.000/person/fit02/person_fit.pkl": b"covered by the npz",
    "sequences/Date02_Sub02_toolbox/t0003.000/person/fit02/person_fit.pkl": b"frame fit 1",
    "sequences/Date02_Sub02_toolbox/t0003.033/person/fit02/person_fit.pkl": b"frame fit 2",
    "sequences/Date02_Sub02_toolbox/t0003.033/k1.color.jpg": b"an image",  # not part of the source
    "sequences/Date02_Sub02_toolbox/info.json": b'{"gender": "male"}',  # part of it (the gender)
}

# (corpus, tree, {source id: (sha256 pinned from the code before member_glob, files relative to the source)})
CASES = [
    ("proxd", PROXD, {
        "PROXD/N0Sofa_00145_01": (
            "ad2659180266ae0c64fe3a24d62435e8d55a4c7b66535947f645c1a9b53980b0",
            ["results/s001_frame_00001__00.00.00.029/000.pkl", "results/s001_frame_00002__00.00.00.062/000.pkl"]),
    }),
    ("egobody", EGOBODY, {
        "smplx_interactee_train/recording_20210911_S03_S08_01/body_idx_1": (
            "175d87256a44a002373b8179dd3355034991d4dd04a615e8b312da768a38ccb6",
            ["results/frame_02010/000.pkl", "results/frame_02011/000.pkl"]),
    }),
    ("behave", BEHAVE, {
        "behave-30fps-params-v1/Date01_Sub01_box/smpl_fit_all.npz": (
            "7c1a53ba37a2ac1fd12a0a789070f933c2cbc867920f52f56a6b7eab35264860", ["."]),
        "sequences/Date02_Sub02_toolbox": (
            "cb64fd03b6f8e9e8731e9f5226082aa6e8560e1fdc6d9c9037184d68aa0464de",
            ["info.json", "t0003.000/person/fit02/person_fit.pkl", "t0003.033/person/fit02/person_fit.pkl"]),
    }),
]


def write_tree(root: Path, tree: dict[str, bytes]) -> None:
    for rel, data in tree.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)


@pytest.mark.parametrize("corpus, tree, expected", CASES, ids=[case[0] for case in CASES])
def test_folder_sources_and_their_hash_do_not_change(corpus, tree, expected, tmp_path):
    write_tree(tmp_path, tree)
    adapter = get_corpus(corpus)
    found = adapter.discover(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in found] == sorted(expected)
    for source in found:
        sha, files = expected[source.relative_to(tmp_path).as_posix()]
        assert [Path(f).relative_to(source).as_posix() for f in adapter.source_files(source)] == files
        assert adapter.source_sha256(source) == sha, f"{corpus} {source.name}: resume key changed"


def test_a_single_file_source_hashes_as_its_bytes(tmp_path):
    write_tree(tmp_path, BEHAVE)
    npz = tmp_path / "behave-30fps-params-v1/Date01_Sub01_box/smpl_fit_all.npz"
    assert get_corpus("behave").source_sha256(npz) == file_sha256(npz)


def test_member_glob_must_be_a_fixed_depth_tail_of_a_pattern():
    with pytest.raises(TypeError, match="must not hold"):
        type("Deep", (CorpusAdapter,), {"patterns": ("a/**/x.pkl",), "member_glob": "**/x.pkl"})
    with pytest.raises(TypeError, match="no pattern ends in"):
        type("Loose", (CorpusAdapter,), {"patterns": ("a/*/x.pkl",), "member_glob": "y/*.pkl"})


class _Toy(CorpusAdapter):
    name = "toy"  # not registered
    family = "smplx"
    native_fps: ClassVar[float | None] = 30.0


def _motion(frames: int = 3) -> dict:
    return {"poses": np.zeros((frames, 52, 3)), "trans": np.zeros((frames, 3)), "betas": np.zeros(10),
            "gender": "female"}


def test_sequence_fills_the_provenance_the_adapter_knows(tmp_path):
    root = tmp_path / "corpus"
    path = root / "sub" / "walk.npz"
    seq = _Toy().sequence(path, root, person=1, meta={"capture": "sub"}, **_motion())
    assert (seq.corpus, seq.source, seq.family, seq.fps, seq.person) == ("toy", "sub/walk.npz", "smplx", 30.0, 1)
    assert seq.meta == {"capture": "sub"} and seq.gender == "female"
    own = _Toy().sequence(path, root, fps=120.0, family="smplh", **_motion())
    assert (own.fps, own.family, own.person, own.meta) == (120.0, "smplh", 0, {})


def test_sequence_needs_a_rate_where_files_store_their_own(tmp_path):
    class PerFile(_Toy):
        native_fps = None

    with pytest.raises(TypeError, match="fps"):
        PerFile().sequence(tmp_path / "a.npz", tmp_path, **_motion())
