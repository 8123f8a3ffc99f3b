name: arctic
title: "ARCTIC: A Dataset for Dexterous Bimanual Hand-Object Manipulation (Fan et al., CVPR 2023)"
homepage: https://arctic.is.tue.mpg.de
licence: ARCTIC licence (non-commercial scientific research only)
obtain: >-
  Register on the homepage, accept the licence and download raw_seqs and meta with the official
  scripts (zc-alexfan/arctic docs/data). Point MOB at arctic_data/data (the folder holding raw_seqs/
  and meta/).
adapter: arctic
family: smplx
native_fps: 30
up_axis: z
units: m
mirror: true
expected_sequences: 1200
exclusions:
  - "raw_seqs/*/*.mano.npy, *.object.npy, *.egocam.dist.npy: hands-only, object and camera files, not read"
format_source:
  - repository: zc-alexfan/arctic
    file: docs/data/data_doc.md
  - repository: zc-alexfan/arctic
    file: src/arctic/preprocess_dataset.py
  - repository: zc-alexfan/arctic
    file: common/body_models.py
  - repository: zc-alexfan/arctic
    file: common/viewer.py
layout: |
  <MOB_DATA_ROOT>/ARCTIC/raw_seqs/s01 .. s10/<obj>_<action>_<NN>.smplx.npy   SMPL-X dict (read)
  <MOB_DATA_ROOT>/ARCTIC/raw_seqs/<sid>/<seq>.mano.npy, .object.npy, .egocam.dist.npy (not read)
  <MOB_DATA_ROOT>/ARCTIC/meta/misc.json                  per-subject gender, cameras (gender read)
  <MOB_DATA_ROOT>/ARCTIC/meta/subject_vtemplates/<sid>.obj  personalised template (not read)
  smplx.npy keys (np.load(allow_pickle=True).item()): transl [T,3], global_orient [T,3], body_pose [T,63],
  jaw/leye/reye_pose [T,3], left/right_hand_pose [T,45] full axis-angle (flat_hand_mean=True)
notes: >-
  Unconfirmed: the frame rate (30 fps, the official viewer's playback rate; nothing in the files) and
  the up axis of the world frame (undocumented; z-up assumed as for GRAB's Vicon world from the same lab).
  The adapter checks the assumption: a sequence whose body leans more than 30 degrees from +z on the
  median (the upright check every adapter shares) fails naming the axis it points to; if every ARCTIC file fails that way, change up_axis. Gender from
  meta/misc.json, neutral for a subject it does not list. No betas are stored (shape is the personalised
  vtemplate, issue zc-alexfan/arctic#37): zeros(10). Jaw and eyes dropped. The paper's 1.2k sequences
  vs about 339 released sequences is not reconciled here.
