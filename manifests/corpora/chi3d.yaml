name: chi3d
title: "CHI3D: Three-Dimensional Reconstruction of Human Interactions (Fieraru et al., CVPR 2020)"
homepage: https://ci3d.imar.ro
licence: CHI3D licence (non-commercial academic research only)
obtain: >-
  Request access on the homepage, accept the licence and download chi3d (train split). Point MOB at the
  chi3d folder (the one holding train/).
adapter: chi3d
family: smplx
native_fps: 50
up_axis: z
units: m
mirror: true
expected_sequences: 700
exclusions:
  - "test/: no ground truth released (evaluation server); nothing to read there"
format_source:
  - repository: sminchisescu-research/imar_vision_datasets_tools
    file: README.md
  - repository: sminchisescu-research/imar_vision_datasets_tools
    file: util/dataset_util.py
  - repository: sminchisescu-research/imar_vision_datasets_tools
    file: util/smplx_util.py
  - repository: muelea/buddi
    file: llib/data/preprocess/chi3d.py
layout: |
  <MOB_DATA_ROOT>/CHI3D/train/<subject>/smplx/<action>.json   both persons' SMPL-X (read), e.g. "Grab 4.json"
  <MOB_DATA_ROOT>/CHI3D/train/<subject>/camera_parameters/<camera>/<action>.json, joints3d_25/, gpp/,
  videos/, interaction_contact_signature.json (not read)
  smplx json keys, leading person axis P (2; 1 in downloads before mid-2023; none in the first
  release: [T, ...], read as one person): transl [P,T,3],
  global_orient [P,T,1,3,3], body_pose [P,T,21,3,3], left/right_hand_pose [P,T,15,3,3],
  jaw/leye/reye_pose [P,T,1,3,3] rotation matrices, betas [P,T,10], expression [P,T,10]
notes: >-
  One sequence per person: person 0 = w_markers, 1 = wo_markers (same source, so a capture stays together
  in the split). Rotation matrices converted to axis-angle; jaw and eyes dropped; neutral SMPL-X with the
  first frame's betas. Unconfirmed: 50 fps (a third-party Fit3D loader's default; nothing in the files or
  toolbox) and the z-up world (inferred from BUDDI's world-to-camera-like rotation); the adapter checks that
  each person is upright in that world (median tilt of the body's up axis at most 30 degrees, the
  check every adapter shares) and fails naming the axis otherwise. Per-key shapes
  other than global_orient's rank are inferred from toolbox/BUDDI indexing; mismatches fail naming the key.
