# L1 variant of the weighted loss: pos_weight·|p̂ − p|₁ + beta·|q̂ − q|₁
_target_: reloc.models.losses.L1Loss  # one per stream, with the stream's keys below (reloc.models.losses.build_loss)
aux_weights: [0.3, 0.3, 1.0] # weights of the regression-1, regression-2 and final heads in training
color: {pos_weight: 1.0, beta: 250.0}  # colour stream and RGB / early-fusion PoseNets (paper: 1, 250)
depth: {pos_weight: 1.2, beta: 300.0}  # depth stream and depth-only PoseNets (paper: 1.2, 300)
fused: {pos_weight: 1.0, beta: 250.0}  # the dual-stream output (stages two and three)
