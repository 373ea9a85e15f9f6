# PoseNet on a depth encoding alone (encoding=single|triple|normals|jet|mnd; the paper's Table I)
name: posenet
input: depth           # rgb | depth | rgbd (early fusion, channels concatenated)
depth_encoding: null  # null: the global encoding= choice
backbone: googlenet
pretrained: null
dropout: 0.5
