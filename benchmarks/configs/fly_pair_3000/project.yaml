# bkind-multi project written by `bkind import`.
# SLEAP fly_pair_3000.analysis.h5: agents 1..2 = track_0, track_1; keypoints head, thorax, abdomen, wingL, wingR, forelegL4, forelegR4, midlegL4, midlegR4, hindlegL4, hindlegR4, eyeL, eyeR.
# Frames 0..2399 of fly_pair_3000.mp4 are fly_pair_3000_train, 2400..2999 fly_pair_3000_test (scored).
# Video ids -> source files and sequence names: sources.csv
# Variant: bkind-multi (discover.masking = per_agent).
workdir: runs/bkind-multi
agents: 2
device: auto
videos:
- id: fly_pair_3000_train
  path: ../../../../shared/data/flies/fly_pair_3000.mp4
  split: train
  frames:
  - 0
  - 2400
  keypoints_gt: gt/fly_pair_3000_train.keypoints.parquet
- id: fly_pair_3000_test
  path: ../../../../shared/data/flies/fly_pair_3000.mp4
  split: test
  frames:
  - 2400
  - 3000
  keypoints_gt: gt/fly_pair_3000_test.keypoints.parquet
stages:
  discover:
    keypoints: 10
    frame_gap: 3
    epochs: 3
    steps_per_epoch: 200
    masking: per_agent
