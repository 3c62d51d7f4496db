"""Bring what LangSplat, LangSplatV2 and Occam's LGS train into genls (``genls import``).

:mod:`.torch_ckpt` loads their ``.pth`` files safely (weights only), :mod:`.captures` reads the
Gaussian tuples their training saves, :mod:`.langsplat_ae` converts LangSplat's autoencoder and
:mod:`.importer` turns the level checkpoints into one genls language field (docs/design.md,
"Importing LangSplat-family results").
"""
