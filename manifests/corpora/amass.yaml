name: amass
title: "AMASS: Archive of Motion Capture as Surface Shapes (Mahmood et al., ICCV 2019)"
homepage: https://amass.is.tue.mpg.de
licence: AMASS licence (non-commercial scientific research only)
obtain: >-
  Register on the homepage, accept the licence and download the SMPL+H G archives
  (one tar.bz2 per source archive). MOB never redistributes AMASS.
adapter: amass
family: smplh
native_fps: stored per file (mocap_framerate; mocap_frame_rate in the SMPL-X release)
up_axis: z
units: m
mirror: false
expected_sequences: 17900
exclusions:
  - "*/shape.npz: per-subject body shape (betas, gender), no motion; reported as skipped"
  - "*/<gender>_stagei.npz: MoSh++ stage-I file beside the SMPL-X takes (shape, marker layout), no motion; reported as skipped"
format_source:
  - repository: nghorbani/amass
    file: src/amass/data/prepare_data.py
  - repository: nghorbani/moshpp
    file: src/moshpp/mosh_head.py
  - repository: nghorbani/human_body_prior
    file: src/human_body_prior/body_model/body_model.py
layout: |
  <MOB_DATA_ROOT>/AMASS/<archive>/<subject>/<take>_poses.npz   (SMPL+H G)
  <MOB_DATA_ROOT>/AMASS/<archive>/<subject>/<take>_stageii.npz (SMPL-X N)
  keys: poses [T,156|165], trans [T,3], betas [16], gender (str or bytes),
  mocap_framerate | mocap_frame_rate, dmpls [T,8] (ignored)
  SMPL-X N takes as MoSh++'s load_as_amass_npz writes them also hold markers_latent, latent_labels,
  markers_latent_vids (a pickled dict), mocap_time_length, num_betas, root_orient, pose_body,
  pose_hand, pose_jaw, pose_eye, v_template: never decompressed
notes: >-
  Only the members used are read (an object array in a member nobody reads is no error; one in a
  member we read is refused). Files with neither poses nor trans (shape.npz, <gender>_stagei.npz)
  are skipped, not failed. The paper does not mirror AMASS. Poses are SMPL-H with a flat hand mean; SMPL-X files
  (165 values) drop jaw and eyes.
