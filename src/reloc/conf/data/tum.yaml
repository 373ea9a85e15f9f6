# TUM RGB-D: one sequence folder to train on, another to test on
defaults:
  - base
  - _self_
source: tum
root: ???             # training sequence, e.g. /data/tum/rgbd_dataset_freiburg1_room
test_root: ???        # test sequence folder
short_side: 112       # the CPU default, as the rendered benchmark (640x480 -> 149x112, crop 96x128); paper: 256
reader_kwargs:
  intrinsics: auto    # auto (from the folder name)|freiburg1|freiburg2|freiburg3
  max_dt: 0.02        # seconds: rgb/depth/groundtruth association tolerance
