"""The self-check of genls's rasterizer kernels and its benchmark beside gsplat: a user command,
``python -m genls_cli.selfcheck`` (see :mod:`genls_cli.selfcheck.cli`), that needs nothing but the
installed package: its scenes are generated from seeds (:mod:`genls_cli.selfcheck.workloads`)."""
