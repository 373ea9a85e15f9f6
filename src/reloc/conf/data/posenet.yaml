# PoseNet / Cambridge text format (dataset_train.txt, dataset_test.txt): RGB only, no depth
defaults:
  - base
  - _self_
source: posenet
root: ???
short_side: 256
