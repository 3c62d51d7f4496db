"""A language field on disk: a Gaussian PLY with ``lang_<level>_<i>`` latents and the autoencoder
that decodes them, loaded together with the checks query, eval and pca-viz share."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from genls_cli.choices import LEVELS
from genls_cli.errors import GenlsError
from genls_cli.formats.ply import GaussianCloud, read_ply
from genls_cli.splats import Gaussians


class LangField:
    """A language PLY and its autoencoder. ``cloud`` (all Gaussian parameters) and ``gaussians``
    (tensors on ``device``) load on first use when the field came from a sidecar
    (:mod:`genls_cli.formats.sidecar`): a 3D query reads only the means and latents."""

    def __init__(self, path: Path, cloud: GaussianCloud | None, gaussians: Gaussians | None,
                 ae: torch.nn.Module | None, ae_path: Path | None, ae_sha256: str | None, sha_matches: bool | None, device: str, sidecar=None) -> None:
        self.path, self.ae, self.ae_path, self.ae_sha256 = path, ae, ae_path, ae_sha256
        self.sha_matches, self.device, self.sidecar = sha_matches, device, sidecar
        self._cloud, self._gaussians = cloud, gaussians
        self._lang: dict[str, torch.Tensor] = {}

    @property
    def cloud(self) -> GaussianCloud:
        if self._cloud is None:
            self._cloud = read_ply(self.path)
        return self._cloud

    @property
    def gaussians(self) -> Gaussians:  # float32 tensors on ``device``; ``lang`` = {level: (N, k)}
        if self._gaussians is None:
            self._gaussians = Gaussians.from_cloud(self.cloud, device=self.device)
        return self._gaussians

    @property
    def levels(self) -> tuple[str, ...]:
        return self.sidecar.levels if self._cloud is None and self.sidecar is not None else self.cloud.levels

    @property
    def latent_dim(self) -> int:
        return self.sidecar.lang_dim if self._cloud is None and self.sidecar is not None else self.cloud.lang_dim

    @property
    def num(self) -> int:
        return self.sidecar.num if self._cloud is None and self.sidecar is not None else self.cloud.num

    @property
    def means(self) -> np.ndarray:
        """(N, 3) float32 Gaussian centres (read-only when from a sidecar)."""
        return self.sidecar.means if self._cloud is None and self.sidecar is not None else self.cloud.means

    def latents(self, level: str) -> torch.Tensor:
        if self._gaussians is not None or self.sidecar is None:
            return self.gaussians.lang[level]
        if level not in self._lang:
            self._lang[level] = torch.from_numpy(np.array(self.sidecar.lang[level])).to(self.device)
        return self._lang[level]

    def has_language(self, level: str) -> torch.Tensor:
        """(N,) bool: the Gaussian carries a latent at ``level`` (fit-lang writes zeros where not)."""
        return self.latents(level).abs().amax(dim=1) > 0

    def check_levels(self, levels: tuple[str, ...] | None) -> tuple[str, ...]:
        if levels is None:
            return self.levels
        missing = [lv for lv in levels if lv not in self.levels]
        if missing:
            raise GenlsError(f"{self.path}: no latents for level {missing[0]} (the file has "
                             f"{', '.join(self.levels)})")
        return levels


def check_field(path: Path, cloud, ae_latent_dim: int) -> None:
    if not cloud.lang:
        raise GenlsError(f"{path}: the PLY has no language latents (no lang_<level>_<i> properties); "
                         "make them with `genls fit-lang`")
    if cloud.lang_dim != ae_latent_dim:
        raise GenlsError(f"{path}: latents are {cloud.lang_dim}-d but the autoencoder's latent is "
                         f"{ae_latent_dim}-d (a different autoencoder?)")


def open_language_field(ply: str | Path, ae: str | Path | None = None, device: str = "cpu", force: bool = False,
                        warn: Callable[[str], None] | None = None, sidecar: str | Path | None = None) -> LangField:
    """Open a language PLY and, with ``ae``, its autoencoder: the one place query, eval, pca-viz
    and the viewer check that they belong together.

    Errors (one line): a PLY without latents, an unknown level, a latent size that differs from
    the autoencoder's. When the autoencoder's weights sha256 differs from the ``ae_sha256`` the
    PLY records, the latents were made in another latent space: a GenlsError unless ``force``,
    in which case ``warn`` (default: warnings.warn) is told and loading continues. Without
    ``ae`` the field's ``ae`` is None (latents only: nothing decodes them).

    ``sidecar``: a folder for the PLY's memory-mapped sidecar (:mod:`genls_cli.formats.sidecar`):
    the means and latents come from it (built on the first call) and the full PLY is parsed
    only if ``cloud`` or ``gaussians`` is used. ``device`` "auto" is resolved
    (:func:`genls_cli.device.resolve_device`).
    """
    from genls_cli.device import resolve_device

    ply, device = Path(ply), resolve_device(device)
    if sidecar is not None:
        from genls_cli.formats.sidecar import load_sidecar

        src, cloud = load_sidecar(ply, sidecar), None
    else:
        src = cloud = read_ply(ply)
    model = meta = None
    if ae is not None:
        from genls_cli.models.autoencoder import load_autoencoder

        ae = Path(ae)
        model, meta = load_autoencoder(ae, device=device)  # verifies the weights against the sha256
    sha, matches = check_autoencoder(ply, src, ae, model, force, warn, sha=meta["weights_sha256"] if meta else None)
    for lv in src.levels:
        if lv not in LEVELS:
            raise GenlsError(f"{ply}: unknown level {lv}")
    if cloud is None:
        return LangField(ply, None, None, model, ae, sha, matches, device, src)
    return LangField(ply, cloud, Gaussians.from_cloud(cloud, device=device), model, ae, sha, matches, device)


def check_autoencoder(ply: Path, cloud, ae: Path | None = None, model=None, force: bool = False,
                      warn: Callable[[str], None] | None = None, sha: str | None = None) -> tuple[str | None, bool | None]:
    """The checks of a language PLY (a GaussianCloud or its sidecar) against the autoencoder it is
    decoded with: latents present (:func:`check_field`), the same latent size, and the autoencoder
    the PLY records. Returns (the autoencoder's sha256, whether it is the recorded one: None when
    the PLY records none); (None, None) without ``model`` (latents only: nothing decodes them).
    ``sha``: the autoencoder's weights sha256 when the caller has it (load_autoencoder's metadata).

    A different sha256 means the latents were made in another latent space: a GenlsError unless
    ``force``, in which case ``warn`` (default: warnings.warn) is told and loading continues.
    """
    check_field(ply, cloud, cloud.lang_dim if model is None else model.latent_dim)
    if model is None:
        return None, None
    if sha is None:
        from genls_cli.models.autoencoder import autoencoder_sha256

        sha = autoencoder_sha256(ae, verify=False)
    recorded = cloud.meta.get("ae_sha256")
    say = warn or (lambda m: warnings.warn(m, RuntimeWarning, stacklevel=4))
    if not recorded:
        say(f"{ply}: records no autoencoder sha256; cannot check that {ae} is the one it was fitted with")
        return sha, None
    if recorded == sha:
        return sha, True
    msg = (f"{ae}: autoencoder sha256 {sha[:12]}… differs from the {recorded[:12]}… recorded in {ply} "
           "(its latents were fitted with another autoencoder)")
    if not force:
        raise GenlsError(msg + "; pass --force to decode them anyway")
    say(msg + "; continuing because of --force")
    return sha, False


def load_field(ply: str | Path, ae: str | Path, device: str = "cpu", force: bool = False,
               warn: Callable[[str], None] | None = None, sidecar: str | Path | None = None) -> LangField:
    """:func:`open_language_field` with the autoencoder required (everything that decodes)."""
    return open_language_field(ply, ae, device, force, warn, sidecar)
