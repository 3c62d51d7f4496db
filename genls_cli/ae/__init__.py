"""Training, evaluation and ablation of the generalized language autoencoder (ae-pretrain, ae-ablate).

The model and its checkpoint format live in :mod:`genls_cli.models.autoencoder`.
"""
