"""The autoencoder's default architecture, importable without torch (flag checking, help text)."""

IN_DIM = 512
DEFAULT_LATENT_DIM = 16
DEFAULT_ENCODER_DIMS = (256, 128, 64, 32)  # hidden widths: in_dim -> these -> k
DEFAULT_DECODER_DIMS = (32, 64, 128, 256, 256)  # hidden widths: k -> these -> in_dim
NORMS = ("layer", "batch", "none")
MAX_WIDTH = 65536  # the widest layer a checkpoint or a flag may name (the defaults are <= 512)
