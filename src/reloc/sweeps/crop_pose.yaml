# Crop labels (PoseNet RGB, CPU default backbone and budget): every random crop of a frame labelled with the
# frame's pose (crop_pose=false), or with the pose of the camera turned towards the crop's centre (crop_pose=true),
# over three seeds (one seed's 100-frame medians move by a few centimetres and degrees). Also with the frames
# resized to a 128 short side (data.short_side=128: the 96x128 crop then turns the camera by up to 8 degrees).
#   python -m reloc.train -m --config-name crop_pose
defaults:
  - train
  - override model: posenet_rgb
  - _self_

baseline: null

sweep:
  name: crop_pose

hydra:
  sweeper:
    params:
      crop_pose: false,true
      seed: 0,1,2
