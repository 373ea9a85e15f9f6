# PoseNet with early fusion: RGB + single-channel depth (4 input channels)
name: posenet
input: rgbd           # rgb | depth | rgbd (early fusion, channels concatenated)
depth_encoding: single # 3 + 1 = 4 input channels
backbone: googlenet
pretrained: null
dropout: 0.5
