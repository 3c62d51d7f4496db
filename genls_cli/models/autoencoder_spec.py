"""The autoencoder's default architecture, importable without torch (flag checking, help text)."""

IN_DIM = 512
DEFAULT_LATENT_DIM = 16
DEFAULT_ENCODER_DIMS = (256, 128, 64, 32)  # the paper's hidden widths: in_dim -> these -> k
DEFAULT_DECODER_DIMS = (32, 64, 128, 256, 256)  # the paper's hidden widths: k -> these -> in_dim
# ae-pretrain's defaults: a residual autoencoder (the PCA map plus a nonlinear correction of one
# hidden layer each; docs/design.md, "The residual autoencoder")
TRAIN_ENCODER_DIMS = (256,)
TRAIN_DECODER_DIMS = (256,)
NORMS = ("layer", "batch", "none")
MAX_WIDTH = 65536  # the widest layer a checkpoint or a flag may name (the defaults are <= 512)
