# A scanned mesh rendered along a recorded trajectory (e.g. Replica office0 as shipped by nvblox).
# python -m reloc.data.synth synth=replica synth.mesh=/path/office0_mesh.ply synth.trajectory=/path/traj.txt
# Keys not set here come from synth/default.yaml.
defaults:
  - default
  - _self_

scene: mesh                   # render a PLY mesh along a trajectory file
name: replica                 # scene folder name prefix
mesh: null                    # required: PLY triangle mesh with vertex colours (metres), e.g. office0_mesh.ply
trajectory: null              # required: one row-major 4x4 camera-to-world matrix per line, OpenCV axes, e.g. traj.txt
mesh_gamma: 2.5               # the decimated scan's vertex colours are washed out: restore contrast (fit to Replica's renders)
sensor:
  exposure: 0.2               # Replica's own renders of office0 are much darker than its vertex colours (fit to frame000000.jpg)
# Held-out blocks of 100 poses of office0's trajectory are parts of the office the training frames never see (the
# nearest training position of a test frame is 0.26-0.51 m away): a test of extrapolation, not of relocalization.
# The main job's networks miss its test blocks by 0.5-1.2 m, normal's by more than the mean training pose does
# (about 1 m against 0.79 m; docs/results.md, fifth session)
blocks:
  size: 100                   # poses per block of traj.txt (2000 poses: 20 blocks)
  holdout_every: 4            # blocks 3, 7, 11, 15, 19 are held out: 1 validation + 4 test (one per condition)
  gap: 10                     # training skips 10 poses (~9 cm of this path) on either side of a held-out block
  stride: 1                   # every pose of a block
