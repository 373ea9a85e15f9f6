# PoseNet with early fusion: RGB + MND depth (6 input channels)
name: posenet
input: rgbd           # rgb | depth | rgbd (early fusion, channels concatenated)
depth_encoding: mnd    # 3 + 3 = 6 input channels
backbone: googlenet
pretrained: null
dropout: 0.5
