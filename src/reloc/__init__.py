"""reloc: RGB-D indoor camera relocalization with dual-stream CNNs (Li et al., IEEE T-ASE)."""

__version__ = "0.1.0"
