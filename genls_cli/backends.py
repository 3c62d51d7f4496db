"""The rasterizer backends' names, torch-free: the op layer validates with them and the
``--backend`` choice (genls_cli/choices.py) lists them, so ``genls --help`` needs no torch."""

BACKENDS = ("auto", "torch", "cpu", "cuda")
