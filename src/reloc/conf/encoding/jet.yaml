_target_: reloc.data.encodings.EncodingSpec  # what Hydra instantiates (reloc.data.encodings.build_encoding)
method: jet        # depth encoding of the depth stream: single|triple|normals|jet|mnd (paper Table I)
max_depth: 10.0    # metres mapped to 1.0 in the depth channels
normal_sigma: 1.0  # Gaussian smoothing (pixels) of valid depth before normals (Kinect depth is quantised); 0: off
precompute: true   # encode each frame once into the frame cache (reloc.data.cache); false: on the device, every batch
