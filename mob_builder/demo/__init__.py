"""A deterministic demo corpus: plausible human motions written in AMASS's exact npz layout.

``make mob`` on a fresh clone has no licensed motion data; this package writes a small
AMASS-shaped corpus instead, so the whole pipeline (adapter, resampling, posing, voxelizing,
store) runs end to end. Nothing here is captured motion: every sequence is built from a few
keyframed joint-angle curves (walks: foot placements and leg IK) and then *planted* on the
floor with the embedded body.

Layout written by :func:`write_demo_corpus` (mirrors an AMASS sub-dataset)::

    out_dir/DemoSubject01/shape.npz                 betas [16] float64, gender (no poses)
    out_dir/DemoSubject01/walk_straight_01_poses.npz
    out_dir/DemoSubject02/walk_arc_01_poses.npz
    ...

Modules, one per motion kind plus what they share:

* :mod:`~mob_builder.demo.parts`: the pose container, smooth curves, standing arms, legs, spine;
* :mod:`~mob_builder.demo.walks` (straight, arc, S-curve walks; leg geometry and IK),
  :mod:`~mob_builder.demo.turns`, :mod:`~mob_builder.demo.sits`,
  :mod:`~mob_builder.demo.crouches`, :mod:`~mob_builder.demo.reaches`;
* :mod:`~mob_builder.demo.planting`: root translation that keeps the feet on the floor;
* :mod:`~mob_builder.demo.amass_files`: AMASS's keys, dtypes and file variants;
* :mod:`~mob_builder.demo.corpus`: kinds, rates, subjects and seeds of the corpus;
* :mod:`~mob_builder.demo.body`: :class:`DemoBody`, the body model a corpus is made with.

Frames and signs follow :mod:`mob_builder.conventions`; rotation helpers are those of
:mod:`mob_builder.rotations` (a person facing world ``(cos h, sin h, 0)`` has root rotation
:func:`~mob_builder.rotations.body_root_rotation`). There is no module-level body model: one
:class:`DemoBody` is made per :func:`write_demo_corpus` call (or passed in). For the same
``n`` and ``seed`` the files' arrays are identical from run to run (tests hash them).
"""

from mob_builder.demo.amass_files import NUM_BETAS, NUM_DMPLS, RATE_KEYS
from mob_builder.demo.body import DemoBody
from mob_builder.demo.corpus import (
    DURATIONS,
    FRAME_RATES,
    KINDS,
    NUM_SUBJECTS,
    SUBJECT_GENDERS,
    demo_motion,
    write_demo_corpus,
)
from mob_builder.demo.planting import plant
from mob_builder.demo.walks import WALK_KINDS

__all__ = [
    "DURATIONS", "FRAME_RATES", "KINDS", "NUM_BETAS", "NUM_DMPLS", "NUM_SUBJECTS", "RATE_KEYS",
    "SUBJECT_GENDERS", "WALK_KINDS", "DemoBody", "demo_motion", "plant", "write_demo_corpus",
]
