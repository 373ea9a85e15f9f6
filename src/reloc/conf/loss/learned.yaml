# Learned homoscedastic weighting (Kendall & Cipolla 2017): exp(-s_x)·Lx + s_x + exp(-s_q)·Lq + s_q
_target_: reloc.models.losses.LearnedWeightingLoss  # one per stream (reloc.models.losses.build_loss)
aux_weights: [0.3, 0.3, 1.0] # weights of the regression-1, regression-2 and final heads in training
distance: l1                 # l1 | l2 | euclidean: the distance Lx, Lq are measured with
s_x_init: 0.0                # initial log-variance of position
s_q_init: -3.0               # initial log-variance of orientation
