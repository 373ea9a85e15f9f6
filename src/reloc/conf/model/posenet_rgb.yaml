# PoseNet on colour images (Kendall et al.)
_target_: reloc.models.PoseNet  # the network Hydra instantiates (reloc.models.build_model)
name: posenet
input: rgb            # rgb | depth | rgbd (early fusion, channels concatenated)
depth_encoding: null  # null: the global encoding= choice
backbone: efficientnet_lite0  # efficientnet_lite0|1|2 (ImageNet weights from pip; the CPU default) | googlenet (paper) | resnet18 | resnet34 | resnet50 | mobilenet_v3_small | tiny
pretrained: imagenet   # imagenet (EfficientNet-Lite: packaged weights; torchvision archs: the local hub cache, no download) | null | /path/to/state_dict.pt
dropout: 0.5
