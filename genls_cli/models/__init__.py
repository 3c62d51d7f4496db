"""Models: OpenCLIP (image and text towers), SAM, and the generalized language autoencoder."""
