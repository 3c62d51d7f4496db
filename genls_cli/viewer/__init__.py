"""``genls view``: a language field in the browser, through viser (its wheel ships the web client).

The pieces, each testable without a browser:

* :mod:`genls_cli.viewer.display`: what the browser is sent: a fixed-seed subsample of at most
  ``max_splats`` Gaussians as splats (centres, covariances, SH-DC colours, opacities);
* :mod:`genls_cli.viewer.colors`: the colour modes (RGB, relevancy heatmap, selection, PCA);
* :mod:`genls_cli.viewer.frusta`: OpenCV world-to-camera matrices as viser poses (frustums,
  the initial view);
* :mod:`genls_cli.viewer.session`: the state behind the GUI: queries over ALL Gaussians through
  the query package (``genls query``'s 3D path), colours for the displayed ones, export;
* :mod:`genls_cli.viewer.server`: the viser server, its GUI and the signal handling.
"""
