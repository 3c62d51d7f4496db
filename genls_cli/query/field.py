"""A language field on disk: a Gaussian PLY with ``lang_<level>_<i>`` latents and the autoencoder
that decodes them, loaded together with the checks query, eval and pca-viz share."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from genls_cli.errors import GenlsError
from genls_cli.fitting.gaussians import Gaussians
from genls_cli.formats.ply import LEVELS, GaussianCloud, read_ply


@dataclass
class LangField:
    path: Path
    cloud: GaussianCloud
    gaussians: Gaussians  # float32 tensors on ``device``; ``lang`` = {level: (N, k)}
    ae: torch.nn.Module  # LanguageAutoencoder in eval mode on ``device``
    ae_path: Path
    ae_sha256: str
    sha_matches: bool | None  # None: the PLY records no autoencoder
    device: str

    @property
    def levels(self) -> tuple[str, ...]:
        return self.cloud.levels

    @property
    def latent_dim(self) -> int:
        return self.cloud.lang_dim

    @property
    def num(self) -> int:
        return self.cloud.num

    def latents(self, level: str) -> torch.Tensor:
        return self.gaussians.lang[level]

    def has_language(self, level: str) -> torch.Tensor:
        """(N,) bool: the Gaussian carries a latent at ``level`` (fit-lang writes zeros where not)."""
        return self.gaussians.lang[level].abs().amax(dim=1) > 0

    def check_levels(self, levels: tuple[str, ...] | None) -> tuple[str, ...]:
        if levels is None:
            return self.levels
        missing = [lv for lv in levels if lv not in self.levels]
        if missing:
            raise GenlsError(f"{self.path}: no latents for level {missing[0]} (the file has "
                             f"{', '.join(self.levels)})")
        return levels


def check_field(path: Path, cloud: GaussianCloud, ae_latent_dim: int) -> None:
    if not cloud.lang:
        raise GenlsError(f"{path}: the PLY has no language latents (no lang_<level>_<i> properties); "
                         "make them with `genls fit-lang`")
    if cloud.lang_dim != ae_latent_dim:
        raise GenlsError(f"{path}: latents are {cloud.lang_dim}-d but the autoencoder's latent is "
                         f"{ae_latent_dim}-d (a different autoencoder?)")


def load_field(ply: str | Path, ae: str | Path, device: str = "cpu", force: bool = False,
               warn: Callable[[str], None] | None = None) -> LangField:
    """Load a language PLY and its autoencoder.

    Errors (one line): a PLY without latents, a latent size that differs from the autoencoder's.
    When the autoencoder's weights sha256 differs from the ``ae_sha256`` the PLY records, the
    latents were made in another latent space: a GenlsError unless ``force``, in which case
    ``warn`` (default: warnings.warn) is told and loading continues.
    """
    from genls_cli.models.autoencoder import load_autoencoder

    ply, ae = Path(ply), Path(ae)
    cloud = read_ply(ply)
    model, _ = load_autoencoder(ae, device=device)
    sha, matches = check_autoencoder(ply, cloud, ae, model, force, warn)
    g = Gaussians.from_cloud(cloud, device=device)
    for lv in cloud.levels:
        if lv not in LEVELS:
            raise GenlsError(f"{ply}: unknown level {lv}")
    return LangField(ply, cloud, g, model, ae, sha, matches, device)


def check_autoencoder(ply: Path, cloud: GaussianCloud, ae: Path | None = None, model=None,
                      force: bool = False, warn: Callable[[str], None] | None = None) -> tuple[str | None, bool | None]:
    """The checks of a language PLY against the autoencoder it is decoded with (load_field's, and
    pca-viz's, which may have no autoencoder): latents present (:func:`check_field`), the same
    latent size, and the autoencoder the PLY records. Returns (the autoencoder's sha256, whether
    it is the recorded one: None when the PLY records none); (None, None) without ``model``.

    A different sha256 means the latents were made in another latent space: a GenlsError unless
    ``force``, in which case ``warn`` (default: warnings.warn) is told and loading continues.
    """
    from genls_cli.models.autoencoder import autoencoder_sha256

    check_field(ply, cloud, cloud.lang_dim if model is None else model.latent_dim)
    if model is None:
        return None, None
    sha = autoencoder_sha256(ae, verify=False)  # load_autoencoder verified it
    recorded = cloud.meta.get("ae_sha256")
    matches = None if not recorded else recorded == sha
    say = warn or (lambda m: warnings.warn(m, RuntimeWarning, stacklevel=4))
    if matches is False:
        msg = (f"{ae}: autoencoder sha256 {sha[:12]}… differs from the {recorded[:12]}… recorded in {ply} "
               "(its latents were fitted with another autoencoder)")
        if not force:
            raise GenlsError(msg + "; pass --force to decode them anyway")
        say(msg + "; continuing because of --force")
    elif matches is None:
        say(f"{ply}: records no autoencoder sha256; cannot check that {ae} is the one it was fitted with")
    return sha, matches
