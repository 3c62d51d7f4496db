"""File formats: Gaussian PLY, per-image feature NPZ, LangSplat feature files, benchmark labels."""
