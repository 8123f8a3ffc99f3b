name: samp
title: "Stochastic Scene-Aware Motion Prediction (SAMP; Hassan et al., ICCV 2021)"
homepage: https://samp.is.tue.mpg.de
licence: SAMP licence (non-commercial scientific research only)
obtain: >-
  Register on the homepage, accept the licence and download the SMPL-X motion pickles (pkl/*_stageII.pkl).
  The fbx files and the MotionNet/GoalNet training data are other downloads and are not needed. MOB never
  redistributes SAMP.
adapter: samp
family: smplx
native_fps: stored per file (mocap_framerate, 120)
up_axis: z
units: m
mirror: true
expected_sequences: 300
exclusions:
  - "fbx/ and MotionNet/GoalNet data: not SMPL-X parameters; not read"
format_source:
  - repository: nghorbani/moshpp
    file: src/moshpp/mosh_head.py
  - repository: mohamedhassanmus/SAMP
    file: README.md
  - repository: mohamedhassanmus/SAMP
    file: Assets/README.md
  - repository: NVlabs/ProtoMotions
    file: data/scripts/convert_amass_to_proto.py
layout: |
  <MOB_DATA_ROOT>/SAMP/pkl/<name>_stageII.pkl   (e.g. chair_mo001_stageII.pkl, table015_stageII.pkl;
      any *_stageII.pkl below the corpus folder is read)
  pickle (latin1) dict: pose_est_fullposes [T,165] SMPL-X axis-angle (root, body, jaw, eyes, 2x15 fingers),
  pose_est_trans [T,3] m (z up), shape_est_betas [B>=16], mocap_framerate (120),
  optional ps {gender, fitting_model, num_betas}, optional vtemplate_fname, MoSh extras (ignored)
notes: >-
  No official loader for these pickles exists: the SAMP repository's README says "Coming Soon" and the
  Unity README only points to the downloads. The keys, widths, z-up frame and rate follow third-party
  loaders that agree (a SAMP viewer, an InterScene/UniHSI retargeter, ProtoMotions'
  convert_amass_to_proto, which loads them with latin1, treats them like AMASS and keeps
  pose_est_fullposes[:, :66] and [:, 75:], i.e. the standard SMPL-X order). Unconfirmed: gender (ps.gender or a
  top-level gender is used when present; otherwise the sequence is neutral, where third-party code
  hard-codes male), the length of shape_est_betas (read as MoSh++'s own legacy reader, load_as_amass_npz_legacy,
  takes it: shape_est_betas[:ps.num_betas], 16 when ps does not say, none when a personal template
  vtemplate_fname was fitted), flat hand mean (assumed, as in the
  loaders' use_pca=False, flat_hand_mean=True), dtypes, and the pkl/ folder name. Jaw and eyes are
  dropped. Static approach segments are kept (no cropping).
