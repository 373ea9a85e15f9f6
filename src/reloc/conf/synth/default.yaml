# The rendered benchmark (reloc.data.synth): a procedural room in the 7-Scenes layout.
# Extends reloc.data.synth.config.SynthConfig (its schema: a wrong key or type stops at composition, naming it);
# the scene folder is <name>-<hash of these values>.
defaults:
  - schema                    # SynthConfig, registered in Hydra's ConfigStore as synth/schema
  - _self_
scene: room                   # what to render: room (procedural, seeded) | mesh (a PLY mesh along a trajectory file)
name: room                    # scene folder name prefix (a short hash of this config is appended)
seed: 0                       # seeds the room, the camera paths, the people and all sensor noise
width: 320                    # image width in pixels (colour and depth are registered: one camera)
height: 240                   # image height in pixels
fx: 292.5                     # focal length x in pixels (Kinect's 585 at 640x480, halved)
fy: 292.5                     # focal length y in pixels
cx: 160.0                     # principal point x in pixels (pixel centres at integer coordinates)
cy: 120.0                     # principal point y in pixels
fps: 30.0                     # frame rate: camera speed per frame and motion-blur timing
train_sequences: 2            # normal-condition training sequences (room scenes; mesh scenes use every train block)
frames_per_sequence: 200      # frames per training sequence (room scenes)
val_sequences: 1              # normal-condition validation sequences (ValSplit.txt)
val_frames: 100               # frames per validation sequence (room scenes)
test_frames: 100              # frames per test sequence (room scenes)
test_sequences: 1             # test sequences per condition
conditions: [normal, night, fast, dynamic]  # test conditions (paper Table IV), each its own test sequence(s)
mesh: null                    # scene=mesh only, required there: PLY triangle mesh with vertex colours (metres); unused by rooms
trajectory: null              # scene=mesh only, required there: one row-major 4x4 camera-to-world matrix per line (OpenCV axes)
mesh_gamma: 1.0               # scene=mesh: exponent on the 8-bit vertex colours (c**gamma) before sRGB decoding; >1 adds contrast
room:
  size_min: [4.0, 3.5, 2.5]   # smallest room extents x, y, height (m)
  size_max: [5.5, 4.5, 2.9]   # largest room extents x, y, height (m)
  furniture: 9                # pieces of furniture (tables in the middle, shelves/cabinets/sofas/desks/plants along walls)
  posters_per_wall: [1, 3]    # range of posters baked into each wall's paper
  lights: 3                   # point lights under the ceiling (Lambert shading + ambient)
  ambient: 0.3                # ambient share of the median irradiance (the lamps provide the rest)
  texels_per_metre: 128       # texture resolution of walls, floor and furniture
motion:
  waypoint_interval: 1.0      # seconds between the camera path's spline control points
  region: [1.6, 1.2]          # extents x, y (m) of the area in the room's middle the operator walks around in
  radius: [0.3, 1.0]          # range of the walk's distance from the centre, as a fraction of region/2
  wall_margin: 0.9            # minimum distance (m) of the camera from the walls (the region is clipped to it)
  height: [1.15, 1.7]         # camera height range (m); furniture in the middle stays lower
  turn_rate_deg: 45.0         # mean panning rate (deg/s) as the operator walks round, looking outwards
  yaw_jitter_deg: 20.0        # random deviation of the view direction from straight outwards (deg)
  pitch_mean_deg: -12.0       # mean camera pitch (deg, negative = looking down)
  pitch_std_deg: 12.0         # pitch variation (deg)
  roll_std_deg: 3.0           # roll variation (deg)
  shake_translation: 0.002    # hand tremor amplitude (m)
  shake_rotation_deg: 0.25    # hand tremor amplitude (deg)
  shake_frequency: [1.5, 7.0] # hand tremor frequency range (Hz)
sensor:
  min_depth: 0.4              # nearest valid depth (m); closer pixels are 0
  max_depth: 6.0              # farthest valid depth (m); farther pixels are 0
  depth_noise: true           # add axial depth noise (false: exact depth, still quantised to mm)
  sigma_base: 0.0012          # depth noise sigma(z) = base + quad*(z - z0)^2 + angle term (m), Nguyen et al. 2012
  sigma_quad: 0.0019          # quadratic growth of the depth noise with distance (1/m)
  sigma_z0: 0.4               # distance (m) of the minimum depth noise
  sigma_angle: 0.0001         # incidence-angle term of the depth noise: c/sqrt(z) * theta^2/(pi/2 - theta)^2
  grazing_deg: 78.0           # depth is missing where the surface is seen more obliquely than this (deg)
  edge_relative: 0.04         # depth jumps larger than this fraction of z are discontinuities (missing depth)
  edge_width: 1               # half-width (pixels) of the missing band along depth discontinuities
  dropout: 0.001              # fraction of depth pixels missing at random
  color_noise: true           # add shot and read noise to colour (false: noise-free colour)
  full_well: 4000.0           # electrons at full scale (shot noise: fewer electrons, noisier image)
  read_noise: 2.5             # read noise (electrons, standard deviation)
  adc_bits: 10                # ADC bits of the linear raw signal before the sRGB curve and 8-bit output
  exposure: 1.0               # exposure: linear radiance times this is the fraction of full scale
  blur_sigma: 0.5             # lens blur (Gaussian sigma, pixels)
night:
  light: 0.015                # scene radiance relative to normal light
  gain: 3.0                   # analogue gain the camera applies in the dark (amplifies the noise too)
fast:
  speed: 3.0                  # camera speed relative to a normal sequence (room: path time scale; mesh: pose stride)
  exposure: 0.5               # shutter open time as a fraction of the frame interval (motion blur length)
  subframes: 8                # renders averaged over the exposure for motion blur
  depth_disagreement: 0.05    # depth is missing where sub-frame depths spread more than this (m)
  depth_noise_scale: 2.0      # depth noise multiplier during fast motion
dynamic:
  people: 3                   # people walking through the view in a dynamic sequence
  speed: [0.6, 1.3]           # walking speed range (m/s)
  distance: [1.3, 2.6]        # how far ahead of the camera (m) each person crosses its view
  height: [1.55, 1.9]         # body height range (m)
blocks:
  size: 100                   # scene=mesh: poses per block of the trajectory file
  holdout_every: 4            # scene=mesh: every k-th block is held out for validation/test, the rest is training
  gap: 10                     # scene=mesh: training skips this many poses next to a held-out block (no near-duplicates)
  stride: 1                   # scene=mesh: use every n-th pose of a block
