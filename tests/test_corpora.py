"""Corpus adapters against faithful fixtures of each official release (see tests/corpus_fixtures).

The contract every adapter meets: ``discover`` finds exactly the released motion files; ``read``
recovers the known z-up motion the fixture encoded (rotations and translation to 1e-4 in the
source's own world, frame changes exact about the posing body's pelvis; frame rate, gender,
persons); bad files fail with the file named and
the build goes on.
"""

from __future__ import annotations

import numpy as np
import pytest

from mob_builder.corpora import get_corpus, list_corpora
from mob_builder.corpora.common import relaxed_hand_pose
from mob_builder.errors import SkippedSource
from mob_builder.rotations import axis_angle_to_matrix
from mob_builder.store.reader import MobStore
from pipeline.ingest import ingest
from tests.corpus_fixtures import CorpusFixture, fixtures

FIXTURES = fixtures()
PAPER_CORPORA = {"amass", "gta_human", "flag3d", "circle", "fit3d", "grab", "aistpp", "arctic", "chi3d", "behave",
                 "egobody", "samp", "proxd"}


def test_every_paper_corpus_has_an_adapter_and_a_fixture():
    assert PAPER_CORPORA <= set(list_corpora())
    assert set(list_corpora()) <= set(FIXTURES)  # every adapter, paper corpus or generic, has a fixture
    assert {name for name in list_corpora() if get_corpus(name).paper_corpus} == PAPER_CORPORA


def test_fixture_contract_is_explicit():
    """A misspelt contract field fails at once; per-source person counts cover every source."""
    chi3d = FIXTURES["chi3d"]
    with pytest.raises(TypeError, match="person"):
        CorpusFixture(corpus="chi3d", references=chi3d.references, write=chi3d.write, person=2)
    assert chi3d.persons_per_source(2) == (2, 1)
    with pytest.raises(ValueError, match="chi3d"):
        chi3d.persons_per_source(3)
    assert FIXTURES["amass"].persons_per_source(2) == (1, 1)


def write_fixture(corpus, root, seed=0):
    fixture = FIXTURES[corpus]
    refs = fixture.references(np.random.default_rng(seed))
    sources = fixture.write(root, refs)
    assert len(sources) == len(refs)
    return fixture, refs, sources


def assert_same_rotations(got, want, what):
    np.testing.assert_allclose(axis_angle_to_matrix(np.asarray(got, np.float64)), axis_angle_to_matrix(want),
                               atol=1e-4, err_msg=what)


@pytest.mark.parametrize("corpus", sorted(FIXTURES))
def test_adapter_recovers_the_fixture_motion(corpus, tmp_path):
    root = tmp_path / corpus
    fixture, refs, sources = write_fixture(corpus, root)
    adapter = get_corpus(corpus, fixture.options)
    skipped_names = set(fixture.skipped)
    found = adapter.discover(root)
    assert sorted(p for p in found if p.name not in skipped_names) == sorted(sources)
    for path in found:
        if path.name in skipped_names:
            with pytest.raises(SkippedSource):
                adapter.read(path, root)
    for path, persons, declared in zip(sources, refs, fixture.persons_per_source(len(sources))):
        sequences = adapter.read(path, root)
        assert len(sequences) == len(persons) == declared, (
            f"{corpus} {path.name}: {len(sequences)} sequences read, {len(persons)} written, {declared} declared")
        for person, (seq, ref) in enumerate(zip(sequences, persons)):
            where = f"{corpus} {path.name} person {person}"
            assert seq.corpus == corpus and seq.person == person
            assert seq.family in (fixture.families or (adapter.family,)), where
            assert seq.source == adapter.relative(path, root)
            assert seq.fps == pytest.approx(ref.fps, rel=1e-6), where
            assert seq.num_frames == ref.num_frames, where
            assert_same_rotations(seq.poses[:, 0], ref.global_orient, f"{where}: root orientation (z-up world)")
            assert_same_rotations(seq.poses[:, 1:22], ref.body_pose, f"{where}: body pose")
            if fixture.check_hands:
                assert_same_rotations(seq.poses[:, 22:], ref.hand_pose, f"{where}: hand pose")
            else:
                hands = seq.poses[:, 22:]
                assert np.allclose(hands, 0) or np.allclose(hands, relaxed_hand_pose(), atol=1e-5), where
            # exact, in the source's own world (scan, scene, mocap world turned z-up): no constant shift
            np.testing.assert_allclose(seq.trans.astype(np.float64), ref.transl, atol=1e-4,
                                       err_msg=f"{where}: translation")
            if fixture.gender_stored:
                assert seq.gender == ref.gender, where


BAD_CASES = sorted((corpus, name) for corpus, fixture in FIXTURES.items() for name in fixture.bad)


@pytest.mark.parametrize("corpus, case", BAD_CASES)
def test_bad_input_is_reported_and_the_build_goes_on(corpus, case, tmp_path):
    root = tmp_path / corpus
    fixture, refs, sources = write_fixture(corpus, root)
    writer, reason = fixture.bad[case]
    bad = writer(root)
    out = tmp_path / "mob.zarr"
    options = fixture.options
    summary = ingest(root, out, corpus=corpus, workers=0, progress=False, mirror=False, corpus_options=options)
    adapter = get_corpus(corpus, options)
    failed = {f["source_id"]: f["reason"] for f in summary.failed}
    bad_id = adapter.relative(bad, root)
    assert bad_id in failed, f"{case}: {bad_id} not reported; failures: {failed}"
    assert reason in failed[bad_id], failed[bad_id]
    assert len(failed) == 1, failed
    stored = set(MobStore(str(out)).table["source_path"])
    assert stored == {adapter.relative(p, root) for p in sources}
