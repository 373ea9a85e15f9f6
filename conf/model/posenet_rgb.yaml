# PoseNet on colour images (Kendall et al.)
name: posenet
input: rgb            # rgb | depth | rgbd (early fusion, channels concatenated)
depth_encoding: null  # null: the global encoding= choice
backbone: googlenet
pretrained: null
dropout: 0.5
