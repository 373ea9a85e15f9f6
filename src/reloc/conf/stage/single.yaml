# One network trained on its own: the PoseNet baselines (model=posenet_*)
name: single
