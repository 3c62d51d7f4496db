"""LangSplat's autoencoder (its autoencoder/model.py and train.py) as a genls autoencoder.

Their ``best_ckpt.pth`` is a plain state dict of ``encoder`` = Linear, then (BatchNorm1d, ReLU,
Linear) repeated, and ``decoder`` = Linear, then (ReLU, Linear) repeated, with the latent and the
output L2-normalised: exactly :class:`~genls_cli.models.autoencoder.LanguageAutoencoder` with
``norm="batch"``, whose state dict has the same names (the ReLUs hold no tensors, so the Linear
layers of the encoder sit at indices 0, 3, 6, ... and the decoder's at 0, 2, 4, ...). The widths
are not stored: they are read off the weight shapes. The running mean and variance are kept, and
genls runs the model in eval mode, as LangSplat's evaluation does.
"""

from __future__ import annotations

import re
from pathlib import Path

from genls_cli.errors import GenlsError
from genls_cli.models.ae_file import check_widths, expected_tensors

_KEY = re.compile(r"^(encoder|decoder)\.(\d+)\.(weight|bias|running_mean|running_var|num_batches_tracked)$")
AE_NAME = "best_ckpt.pth"


def langsplat_architecture(p: Path, state) -> dict:
    """The LanguageAutoencoder arguments of a LangSplat autoencoder state dict, every tensor
    name and shape checked against them (nothing is built or copied)."""
    import torch

    if not isinstance(state, dict) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise GenlsError(f"{p}: not a LangSplat autoencoder (a state dict of tensors, as its train.py saves it)")
    stray = [k for k in state if not (isinstance(k, str) and _KEY.match(k))]
    if stray:
        raise GenlsError(f"{p}: tensor {stray[0]!r} is not one of a LangSplat autoencoder's encoder/decoder layers")

    def linears(part: str) -> list:
        idx = sorted(int(_KEY.match(k).group(2)) for k in state if k.startswith(part + ".") and k.endswith(".weight"))
        return [state[f"{part}.{i}.weight"] for i in idx if state[f"{part}.{i}.weight"].ndim == 2]

    enc, dec = linears("encoder"), linears("decoder")
    if not enc or not dec:
        raise GenlsError(f"{p}: no encoder or no decoder Linear layers: not a LangSplat autoencoder")
    arch = dict(
        in_dim=int(enc[0].shape[1]),
        latent_dim=int(enc[-1].shape[0]),
        encoder_dims=[int(w.shape[0]) for w in enc[:-1]],
        decoder_dims=[int(w.shape[0]) for w in dec[:-1]],
        norm="batch",
    )
    try:
        check_widths(**arch)
    except GenlsError as e:
        raise GenlsError(f"{p}: {e}") from None
    expected = expected_tensors(arch)
    missing, extra = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or extra:
        raise GenlsError(
            f"{p}: layers do not chain as LangSplat's Linear/BatchNorm/ReLU autoencoder "
            f"(missing {missing[:3]}, unexpected {extra[:3]})"
        )
    for name, need in expected.items():
        if tuple(state[name].shape) != tuple(need.shape):
            raise GenlsError(
                f"{p}: tensor {name} has shape {tuple(state[name].shape)}, the layers around it need {need.shape}"
            )
    return arch


def convert_langsplat_autoencoder(p: Path, state):
    """A genls LanguageAutoencoder (eval mode) holding LangSplat's weights and BatchNorm statistics."""
    import torch

    from genls_cli.models.autoencoder import LanguageAutoencoder

    arch = langsplat_architecture(p, state)
    tensors = {
        k: v.detach().to(torch.int64 if k.endswith("num_batches_tracked") else torch.float32) for k, v in state.items()
    }
    for name, t in tensors.items():
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise GenlsError(f"{p}: tensor {name} holds NaN or inf weights")
    model = LanguageAutoencoder(**arch)
    model.load_state_dict(tensors, strict=True)
    return model.eval()


def find_langsplat_autoencoder(path: Path, scene: str | None) -> Path:
    """LangSplat's autoencoder file: ``path`` itself, or found in the folder ``path`` in the
    layouts users keep it in: ``best_ckpt.pth``, ``<scene>/best_ckpt.pth`` (LangSplat's
    ``autoencoder/ckpt/<scene>/``), ``<scene>/ae_ckpt/best_ckpt.pth``, ``ae_ckpt/best_ckpt.pth``;
    without a known scene, the one ``*/best_ckpt.pth`` or ``*/ae_ckpt/best_ckpt.pth`` there."""
    from genls_cli.errors import require_dir

    if not path.is_dir():
        return path  # load_torch_file names a missing file
    root = require_dir(path, "autoencoder folder")
    tried = [root / AE_NAME, root / "ae_ckpt" / AE_NAME]
    if scene:
        tried[1:1] = [root / scene / AE_NAME, root / scene / "ae_ckpt" / AE_NAME]
    for c in tried:
        if c.is_file():
            return c
    found = sorted({*root.glob(f"*/{AE_NAME}"), *root.glob(f"*/ae_ckpt/{AE_NAME}")})
    if not scene and len(found) == 1:
        return found[0]
    hint = f"; it holds {', '.join(str(f.relative_to(root)) for f in found[:4])}" if found else ""
    raise GenlsError(
        f"{root}: no LangSplat autoencoder {' or '.join(str(c.relative_to(root)) for c in tried)}{hint} "
        "(pass the best_ckpt.pth file itself)"
    )
