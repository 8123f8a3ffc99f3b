name: proxd
title: "PROX-D: Resolving 3D Human Pose Ambiguities with 3D Scene Constraints (Hassan et al., ICCV 2019)"
homepage: https://prox.is.tue.mpg.de
licence: PROX licence (non-commercial scientific research only)
obtain: >-
  Register on the homepage, accept the licence and download the qualitative dataset (for cam2world/) and
  the PROXD fittings (PROXD/<rec>/results). Recordings, scans and SDFs are not needed. MOB never
  redistributes PROX.
adapter: proxd
family: smplx
native_fps: 30
up_axis: camera
units: m
mirror: true
expected_sequences: 100
exclusions:
  - "PROXD/<rec>/meshes/: fitted meshes duplicating the parameters; not read"
  - "quantitative/ (MoSh fits of vicon_03301_*): a different release; not read"
format_source:
  - repository: mohamedhassanmus/prox
    file: README.md
  - repository: mohamedhassanmus/prox
    file: prox/viz/viz_fitting.py
  - repository: mohamedhassanmus/prox
    file: prox/fit_single_frame.py
  - repository: mohamedhassanmus/prox
    file: cfg_files/PROXD.yaml
layout: |
  <MOB_DATA_ROOT>/PROX-D/cam2world/<Scene>.json   bare 4x4 list, T_world<-camera (z-up scan frame)
  <MOB_DATA_ROOT>/PROX-D/PROXD/<Scene>_<SubjectID>_<SeqID>/results/s001_frame_%05d__HH.MM.SS.mmm/000.pkl
      pickle (protocol 2) of float32: transl (1,3), global_orient (1,3), body_pose (1,63), betas (1,10)
      (or 'beta'), left/right_hand_pose (1,12) PCA, jaw/leye/reye_pose, expression (1,10),
      pose_embedding (1,32), camera_rotation, camera_translation (ignored)
  One source per recording (its PROXD/<rec> folder); parameters in the OpenCV Kinect colour-camera frame.
notes: >-
  Gender is not stored: subject ids 162, 3452, 159, 3403 are female, all others male (official
  viewer). Hands are 12 PCA coefficients (flat_hand_mean=False); decoding them needs the licensed
  SMPL-X model, so the relaxed (mean) hand is posed. 30 fps is not stored (Kinect rate, HuMoR's
  QUAL_FPS); frames are placed by their frame_%05d number. Missing 000.pkl files, absent frame
  numbers and NaN/inf fits are gaps: up to 0.2 s are interpolated, a longer gap splits the recording into runs
  (each run of at least 0.3 s a sequence of its own, id ...#0@<first slot>, same split), under half the recording's frames usable fails the recording naming its folder. The key list
  and shapes are third-party (HuMoR, an HSI preprocessing repo) and agree with the official save code;
  the 'beta' key variant is HuMoR's note. Betas are fitted per frame and averaged. The scan floor is
  not at z = 0 (the per-sequence floor handles it); cam2world is applied exactly about the posing body's pelvis
  (transl -> R (transl + J0) - J0 + t), so a stored motion lies in its scan's frame and the released
  scan can be overlaid; a cam2world whose rotation is not a rotation (det +1, orthonormal) fails. HuMoR's trimming of 90 static frames per end is not applied.
