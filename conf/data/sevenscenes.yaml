# One Microsoft 7-Scenes scene folder (seq-XX/, TrainSplit.txt, TestSplit.txt), or a flat frame folder
defaults:
  - base
  - _self_
source: 7scenes
root: ???             # e.g. /data/7scenes/chess
short_side: 112       # the CPU default, as the rendered benchmark (640x480 -> 149x112, crop 96x128); paper: 256
