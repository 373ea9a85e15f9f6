# Refinement of the network's pose against a map of the scene built from its training frames (reloc.refine):
# every test frame's depth is aligned to the map from several starts (the network's heads, the nearest training
# poses, a PnP pose from ORB keypoints where colour is registered to depth), the best refined by generalized ICP
# (small_gicp). A frame whose alignment is not accepted keeps the network's pose, flagged refined=false.
_target_: reloc.refine.Refiner
map:                    # the scene map, built from the training frames when a run ends ($RELOC_CACHE/maps)
  frame_step: 2         # every n-th training frame
  stride: 4             # back-project every n-th pixel of each row and column (of a 640-pixel-wide image; scaled)
  voxel: 0.02           # map voxel size (m)
  max_depth: 6.0        # depth beyond this (m) is left out
  color: auto           # ORB keypoints of the training frames for visual starts: auto = where colour is registered
                        # to depth (the rendered benchmark, TUM; not 7-Scenes), true, false
  keypoints: 500        # ORB keypoints per training frame
  neighbors: 10         # neighbours of a point for its GICP covariance
stride: 4               # query depth: every n-th pixel (of a 640-pixel-wide image; scaled)
coarse_voxel: 0.08      # query points for scoring the starts, voxel size (m)
fine_voxel: 0.04        # query points for the final alignment, voxel size (m)
coarse: [0.5, 0.25, 0.1]  # correspondence distances (m; VGICP: voxel sizes) every start is aligned through before it
                        # is scored
coarse_method: gicp     # the coarse levels: gicp (GICP on the map's points at coarse_map_voxel) or vgicp (Gaussian
coarse_map_voxel: 0.1   # voxel maps, whose large voxels blur corners and move the minimum off the true pose)
fine: [0.1, 0.04]       # GICP correspondence distances (m) the best start is refined through (the robust cut-off)
iterations: 10          # Gauss-Newton iterations per level at most
inlier_distance: 0.03   # a query point within this (m) of the map is an inlier (the fitness and the scoring)
nearest_train: 0        # the training poses nearest to the network's pose, as more starts
global_starts: 3        # the training poses at which the frame's depth, unaligned, best fits the map, as more starts
global_voxel: 0.1       # ... fitting within this (m)
min_valid_depth: 0.1    # a frame with less valid depth (fraction of pixels) is not refined
visual:                 # PnP starts from ORB matches (null: off); used where the map has keypoints
  n: 500                # ORB keypoints of the query
  frames: 3             # matched against the keypoints of the n training frames nearest to each head's pose
  ratio: 0.8            # Lowe's ratio test
  reprojection_px: 3.0  # RANSAC inlier threshold (pixels)
  min_inliers: 12       # fewer PnP inliers: no visual start
visual_from: 2          # ... and nearest to this many of the best-scoring starts after their coarse alignment
visual_tolerance: 0.05  # the visual start is chosen when its inlier fraction is within this of the best start's
free_ratio: 0.01        # directions of the Hessian below this share of its largest eigenvalue keep the visual pose
free_space: 0.05        # a map point this much (m) in front of the surface the frame sees there is a free-space violation
free_space_voxel: 0.08  # the map's points checked for violations, voxel size (m)
free_space_floor: 0.0   # subtracted from the violations; measured when a stage sets up its refiner: the violations
                        # of training frames the map leaves out, at their own poses (real poses and depth disagree)
free_space_retry: 0.03  # a result with more violations: the next `retries` distinct starts are refined too, the one
retries: 2              # with the fewest violations kept
confident: 0.9          # a head explaining this share of the frame after the coarse levels, with every direction
confident_degeneracy: 0.02  # constrained (degeneracy at least this) and no violation: no other start is tried
# When a refined pose is accepted: auto chooses the thresholds on the validation split (the most frames with at
# least `precision` of them within 5 cm / 5 deg); or {inlier_fraction, degeneracy, visual_inliers, margin,
# free_space_violation}
accept: auto
precision: 0.99
max_inlier_threshold: 0.6  # the inlier-fraction threshold chosen is at most this: people and other occluders the
                        # validation split may lack lower the fraction of right poses (their points are off the map)
# The thresholds of accept: auto where the validation frames are the test frames (a TUM time-block split), so that
# nothing is chosen on them: what the rendered benchmark's validation split chose in the main job (docs/results.md)
fallback_accept: {inlier_fraction: 0.6, degeneracy: 0.0, visual_inliers: null, margin: -0.045, free_space_violation: 0.0061}
threads: 1              # small_gicp threads per alignment
workers: auto           # processes registering a dataset's frames (auto: one per core, at most 8); the same results
