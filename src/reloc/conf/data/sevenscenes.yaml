# One Microsoft 7-Scenes scene folder (seq-XX/, TrainSplit.txt, TestSplit.txt), or a flat frame folder
defaults:
  - base
  - _self_
source: 7scenes
root: ???             # e.g. /data/7scenes/chess
short_side: 112       # the CPU default, as the rendered benchmark (640x480 -> 149x112, crop 96x128); paper: 256
# 7-Scenes has no validation split: one 50-frame block (1.7 s at 30 Hz) in six of every training sequence is
# the validation split (blocks 5, 11, 17 of a 1000-frame sequence: 15 %), 5 frames dropped on either side
val_blocks: {size: 50, period: 6, gap: 5}
