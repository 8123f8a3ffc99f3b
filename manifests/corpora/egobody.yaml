name: egobody
title: "EgoBody: Human Body Shape and Motion of Interacting People from Head-Mounted Devices (Zhang et al., ECCV 2022)"
homepage: https://sanweiliti.github.io/egobody/egobody.html
licence: EgoBody licence (non-commercial scientific research only)
obtain: >-
  Request access on the homepage, accept the licence and download the release (data_info_release.csv,
  data_splits.csv, calibrations, smplx_interactee_* and smplx_camera_wearer_* fittings; scene_mesh and
  images are not needed). MOB never redistributes EgoBody.
adapter: egobody
family: smplx
native_fps: 30
up_axis: camera
units: m
mirror: true
expected_sequences: 500
exclusions:
  - "smpl_interactee_*/ and smpl_camera_wearer_*/: SMPL fits duplicating the SMPL-X ones; not read"
  - "egocentric_color/, kinect_color/, scene_mesh/: images and scans, no motion"
  - "frames outside start_frame..end_frame of data_info_release.csv: ignored, as in the official renderer"
format_source:
  - repository: sanweiliti/EgoBody
    file: release_renderer_kinect.py
  - repository: sanweiliti/EgoBody
    file: README.md
layout: |
  <MOB_DATA_ROOT>/EgoBody/data_info_release.csv   recording_name, body_idx_0, body_idx_1, body_idx_fpv
                                                  ("<idx> <gender>"), start_frame, end_frame, scene_name
  <MOB_DATA_ROOT>/EgoBody/data_splits.csv         train, val, test
  <MOB_DATA_ROOT>/EgoBody/calibrations/<rec>/cal_trans/kinect12_to_world/<scene_name>.json   {"trans": 4x4}
      (also accepted without the cal_trans/ level, as in the early README)
  <MOB_DATA_ROOT>/EgoBody/smplx_interactee_{train,val,test}/<rec>/body_idx_{i}/results/frame_%05d/000.pkl
  <MOB_DATA_ROOT>/EgoBody/smplx_camera_wearer_{train,val,test}/<rec>/body_idx_{1-i}/results/frame_%05d/000.pkl
      (split suffix optional); each pkl: transl (1,3), global_orient (1,3), body_pose (1,63), betas (1,10),
      left/right_hand_pose (1,12) PCA, jaw/leye/reye_pose (1,3), expression (1,10)
  One source per person (its body_idx_<i> folder); both persons of a recording share meta capture = <rec>.
notes: >-
  Unconfirmed: the up axis of the scene-mesh frame that kinect12_to_world maps into. The best
  evidence (a third-party ProtoMotions converter that finds the scanned floor from faces with
  n_y > 0.9) says y-up, so the adapter applies kinect12_to_world and then y-up -> z-up; it fails a
  sequence whose body leans more than 30 degrees from +z on the median afterwards (the upright
  check every adapter shares), with a message naming this assumption. Hands are 12 PCA coefficients (flat_hand_mean=False); decoding
  them needs the licensed SMPL-X model, so the relaxed (mean) hand is posed. Gender follows the
  official renderer (interactee from body_idx_fpv, camera wearer from body_idx_{1-idx}); the exact
  csv strings ("0 male") are third-party. Per-frame widths and the (1, n) batch shape are third-party.
  Missing or non-finite frames: gaps up to 0.2 s are interpolated, a longer gap splits the folder into runs
  (each run of at least 0.3 s a sequence, id ...#0@<first slot>, same capture and split), under half of start_frame..end_frame usable fails the person's folder. Betas are fitted per
  frame and averaged. Both frame changes are exact about the posing body's pelvis (transl -> R (transl + J0) -
  J0 + t): a stored motion lies in the scene mesh's frame (turned z-up), where the scan overlays it.
