"""The paper's benchmarks: LERF-OVS localization and IoU, 3D-OVS mIoU.

* :mod:`.filters`: the mean and majority filters of LangSplat's evaluation, vectorised;
* :mod:`.lerf`, :mod:`.ovs`: pure scoring functions of per-level relevancy maps;
* :mod:`.frames`: label frames matched to scene cameras by image name;
* :mod:`.scorer`: relevancy maps of a language field (render, decode in chunks, relevancy);
* :mod:`.run`: one scene's run, with skips reported; :mod:`.report`, :mod:`.vis`: its outputs;
* :mod:`.paper`: the paper's numbers and the side-by-side tables.
"""
