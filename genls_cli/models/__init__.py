"""Models: the generalized language autoencoder (and, in other modules, CLIP and SAM wrappers)."""
