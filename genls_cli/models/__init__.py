"""Model loaders shared by the commands: OpenCLIP (image and text towers) and SAM."""
