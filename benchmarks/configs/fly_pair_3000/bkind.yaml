# bkind-multi project written by `bkind import`.
# SLEAP fly_pair_3000.analysis.h5: agents 1..2 = track_0, track_1; keypoints head, thorax, abdomen, wingL, wingR, forelegL4, forelegR4, midlegL4, midlegR4, hindlegL4, hindlegR4, eyeL, eyeR.
# Video ids -> source files and sequence names: sources.csv
# Frames 0..2399 of fly_pair_3000.mp4 are the train clip, 2400..2999 the test clip.
# Variant: bkind (discover.masking = none).
workdir: runs/bkind
agents: 2
device: auto
videos:
- id: fly_pair_3000_train
  path: clips/fly_pair_3000_train.mp4
  split: train
  keypoints_gt: gt/fly_pair_3000_train.keypoints.parquet
- id: fly_pair_3000_test
  path: clips/fly_pair_3000_test.mp4
  split: test
  keypoints_gt: gt/fly_pair_3000_test.keypoints.parquet
stages:
  discover:
    keypoints: 10
    frame_gap: 3
    image_size: 256
    masking: none
