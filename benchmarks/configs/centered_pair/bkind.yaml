# bkind-multi project written by `bkind import`.
# SLEAP centered_pair_predictions.slp: agents 1..2 = 1, 2; keypoints head, neck, thorax, abdomen, wingL, wingR, forelegL1, forelegL2, forelegL3, forelegR1, forelegR2, forelegR3, midlegL1, midlegL2, midlegL3, midlegR1, midlegR2, midlegR3, hindlegL1, hindlegL2, hindlegL3, hindlegR1, hindlegR2, hindlegR3.
# Video ids -> source files and sequence names: sources.csv
# Frames 0..879 of centered_pair_low_quality.mp4 are the train clip, 880..1099 the test clip.
# Variant: bkind (discover.masking = none).
workdir: runs/bkind
agents: 2
device: auto
videos:
- id: centered_pair_train
  path: clips/centered_pair_train.mp4
  split: train
  keypoints_gt: gt/centered_pair_train.keypoints.parquet
- id: centered_pair_test
  path: clips/centered_pair_test.mp4
  split: test
  keypoints_gt: gt/centered_pair_test.keypoints.parquet
stages:
  discover:
    keypoints: 10
    frame_gap: 3
    image_size: 256
    masking: none
