# TUM RGB-D: one sequence folder split by time (reloc.data.readers.TUMRGBD, time_blocks=)
#   python -m reloc.train data=tum_blocks data.root=/path/rgbd_dataset_freiburg1_rpy
# The associated frames, in time order, are cut into blocks of `size` frames; every `period`-th
# block (block b with b % period == period - 1) is held out as the test split, and val = test
# (a development split: there is no third set of frames). The other blocks are the training
# split, less the `gap` frames of a training block next to each held-out block, so that no
# training frame is a near-duplicate of a neighbouring test frame. Defaults: 20-frame blocks
# (~0.7 s at 30 Hz), one in four held out (~25 % of the frames), 2 gap frames on each side.
defaults:
  - tum
  - _self_
root: ???             # the one sequence, e.g. /data/tum/rgbd_dataset_freiburg1_rpy
test_root: null       # no separate test sequence: the test split is the held-out blocks of root
reader_kwargs:
  time_blocks:
    size: 20          # frames per block (>= 1)
    period: 4         # block b is held out (test/val) when b % period == period - 1 (>= 2)
    gap: 2            # training frames dropped next to each held-out block, per side (2*gap < size)
