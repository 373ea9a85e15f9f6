# The paper's dual-stream CNN: colour stream + depth stream (2048 features each), concat, FC 4096, pose
name: dual_stream
backbone: googlenet   # googlenet (paper) | resnet18 | resnet34 | resnet50 | mobilenet_v3_small | tiny
fusion: final         # final (paper) | regression1 (after Icp-3) | regression2 (after Icp-6)
fusion_dim: 4096      # width of the fully connected layer after the concatenation
pretrained: null      # null | imagenet (torchvision cache, no download) | /path/to/state_dict.pt (e.g. Places365 GoogLeNet)
dropout: 0.5          # dropout of the final heads and the fusion layer
same_init: true       # both streams start from the same initial weights
