"""A language field on disk: a Gaussian PLY with ``lang_<level>_<i>`` latents and the autoencoder
that decodes them, loaded together with the checks query, eval and pca-viz share."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from genls_cli.choices import LEVELS
from genls_cli.errors import GenlsError
from genls_cli.formats.ply import NONFINITE_OPACITY, GaussianCloud, read_ply

if TYPE_CHECKING:
    from genls_cli.models.numpy_decoder import NumpyDecoder
    from genls_cli.splats import Gaussians


class LangField:
    """A language PLY and its autoencoder.

    The 3D query side is numpy: ``means``, ``latents(level)`` (from the memory-mapped sidecar
    when the field came from one, :mod:`genls_cli.formats.sidecar`) and ``decoder`` (the
    autoencoder's decoder as numpy arrays). The torch side loads on first use: ``ae`` (the torch
    module), ``gaussians`` (tensors on ``device``) and ``cloud`` (every Gaussian parameter, the
    full PLY parse when the field came from a sidecar). A 3D query uses the first three only,
    so it never imports torch."""

    def __init__(
        self,
        path: Path,
        cloud: GaussianCloud | None,
        ae_path: Path | None,
        ae_sha256: str | None,
        sha_matches: bool | None,
        device: str,
        sidecar=None,
        decoder: NumpyDecoder | None = None,
        ae=None,
    ) -> None:
        self.path, self.ae_path, self.ae_sha256 = path, ae_path, ae_sha256
        self.sha_matches, self.sidecar = sha_matches, sidecar
        self._device, self._decoder, self._ae = device, decoder, ae
        self._cloud, self._gaussians = cloud, None
        self._has: dict[str, np.ndarray] = {}

    @property
    def device(self) -> str:
        """The torch device (``"auto"`` resolved on first use: :func:`genls_cli.device.resolve_device`)."""
        if self._device == "auto" or self._device is None:
            from genls_cli.device import resolve_device

            self._device = resolve_device("auto")
        return self._device

    @property
    def cloud(self) -> GaussianCloud:
        if self._cloud is None:
            self._cloud = read_ply(self.path)
        return self._cloud

    @property
    def gaussians(self) -> Gaussians:  # float32 tensors on ``device``; ``lang`` = {level: (N, k)}
        if self._gaussians is None:
            from genls_cli.splats import Gaussians

            self._gaussians = Gaussians.from_cloud(self.cloud, device=self.device)
        return self._gaussians

    @property
    def ae(self):
        """The torch autoencoder (None for a field opened without one), loaded on first use."""
        if self._ae is None and self.ae_path is not None:
            from genls_cli.models.autoencoder import load_autoencoder

            self._ae, _ = load_autoencoder(self.ae_path, device=self.device)
        return self._ae

    @property
    def decoder(self) -> NumpyDecoder:
        """The autoencoder's decoder as numpy arrays (what a 3D query decodes with)."""
        if self._decoder is None:
            if self._ae is None and self.ae_path is None:
                raise GenlsError(f"{self.path}: no autoencoder was given to decode the latents with")
            from genls_cli.models.numpy_decoder import NumpyDecoder, load_numpy_decoder

            self._decoder = (
                NumpyDecoder.from_module(self._ae) if self._ae is not None else load_numpy_decoder(self.ae_path)[0]
            )
        return self._decoder

    @property
    def _src(self):
        return self.sidecar if self._cloud is None and self.sidecar is not None else self.cloud

    @property
    def levels(self) -> tuple[str, ...]:
        return self._src.levels

    @property
    def latent_dim(self) -> int:
        return self._src.lang_dim

    @property
    def num(self) -> int:
        return self._src.num

    @property
    def means(self) -> np.ndarray:
        """(N, 3) float32 Gaussian centres (read-only when from a sidecar)."""
        return self._src.means

    def latents(self, level: str) -> np.ndarray:
        """(N, k) float32 latents of ``level`` (read-only, memory-mapped when from a sidecar)."""
        return self._src.lang[level]

    def has_language(self, level: str) -> np.ndarray:
        """(N,) bool, read-only: the Gaussian carries a latent at ``level`` (fit-lang writes zeros
        where not). Worked out once per level, in blocks (a fresh (N, k) temporary costs more)."""
        if level not in self._has:
            z = self.latents(level)
            has = np.empty(len(z), bool)
            for s in range(0, len(z), 65536):
                np.any(z[s : s + 65536] != 0, axis=1, out=has[s : s + 65536])
            has.flags.writeable = False
            self._has[level] = has
        return self._has[level]

    def check_levels(self, levels: tuple[str, ...] | None) -> tuple[str, ...]:
        if levels is None:
            return self.levels
        missing = [lv for lv in levels if lv not in self.levels]
        if missing:
            raise GenlsError(f"{self.path}: no latents for level {missing[0]} (the file has {', '.join(self.levels)})")
        return levels


def check_field(path: Path, cloud, ae_latent_dim: int) -> None:
    if not cloud.lang:
        raise GenlsError(
            f"{path}: the PLY has no language latents (no lang_<level>_<i> properties); make them with `genls fit-lang`"
        )
    if cloud.lang_dim != ae_latent_dim:
        raise GenlsError(
            f"{path}: latents are {cloud.lang_dim}-d but the autoencoder's latent is "
            f"{ae_latent_dim}-d (a different autoencoder?)"
        )


def open_language_field(
    ply: str | Path,
    ae: str | Path | None = None,
    device: str = "cpu",
    force: bool = False,
    warn: Callable[[str], None] | None = None,
    sidecar: str | Path | None = None,
    torch_module: bool = False,
) -> LangField:
    """Open a language PLY and, with ``ae``, its autoencoder: the one place query, eval, pca-viz
    and the viewer check that they belong together.

    The autoencoder file is read, and its weights checked against their sha256, once: as the
    numpy decoder (3D queries, no torch), or with ``torch_module`` as the torch module (what
    renders 2D maps: a 2D query, eval, pca-viz), whose numpy decoder is then derived from it.

    Errors (one line): a PLY without latents, an unknown level, a latent size that differs from
    the autoencoder's. When the autoencoder's weights sha256 differs from the ``ae_sha256`` the
    PLY records, the latents were made in another latent space: a GenlsError unless ``force``,
    in which case ``warn`` (default: warnings.warn) is told and loading continues. Without
    ``ae`` the field's ``ae`` is None (latents only: nothing decodes them).

    ``sidecar``: a folder for the PLY's memory-mapped sidecar (:mod:`genls_cli.formats.sidecar`):
    the means and latents come from it (built on the first call) and the full PLY is parsed
    only if ``cloud`` or ``gaussians`` is used. ``device`` (the torch side's) is checked here,
    "auto" resolved on first use (:func:`genls_cli.device.resolve_device`).
    """
    ply = Path(ply)
    if sidecar is not None:
        from genls_cli.formats.sidecar import load_sidecar

        src, cloud = load_sidecar(ply, sidecar), None
    else:
        src = cloud = read_ply(ply)
    decoder = module = meta = None
    if ae is not None and torch_module:
        from genls_cli.device import resolve_device
        from genls_cli.models.autoencoder import load_autoencoder

        ae, device = Path(ae), resolve_device(device)
        module, meta = load_autoencoder(ae, device=device)  # verifies the weights against the sha256
    elif ae is not None:
        from genls_cli.models.numpy_decoder import load_numpy_decoder

        ae = Path(ae)
        decoder, meta = load_numpy_decoder(ae)  # verifies the weights against the sha256; no torch
    sha, matches = check_autoencoder(
        ply, src, ae, module or decoder, force, warn, sha=meta["weights_sha256"] if meta else None
    )
    for lv in src.levels:
        if lv not in LEVELS:
            raise GenlsError(f"{ply}: unknown level {lv}")
    bad = src.meta.get(NONFINITE_OPACITY)
    if bad:
        (warn or (lambda m: warnings.warn(m, RuntimeWarning, stacklevel=2)))(
            f"{ply}: {bad} of {src.num} opacities are NaN or inf: the file is damaged; the 3D query does "
            "not read opacities, but rendering, the viewer and query -o refuse the file"
        )
    if ae is not None and matches is not False:
        note = low_fidelity_note(ply, src.meta)
        if note:
            (warn or (lambda m: warnings.warn(m, RuntimeWarning, stacklevel=2)))(note)
    if device != "auto":
        from genls_cli.device import resolve_device

        device = resolve_device(device)
    return LangField(ply, cloud, ae, sha, matches, device, None if cloud is not None else src, decoder, module)


def low_fidelity_note(ply: Path, meta) -> str | None:
    """The one line for a field whose fit-lang recorded a low autoencoder fidelity
    (docs/design.md, "Autoencoder fidelity"), else None (fidelity fine, or not recorded)."""
    if meta.get("ae_fidelity_ok") != "0":
        return None
    got = ", ".join(
        f"{name} {meta[key]}"
        for key, name in (("ae_fidelity_cosine", "cosine"), ("ae_fidelity_neighbours", "neighbours kept"))
        if key in meta
    )
    return (
        f"{ply}: {'genls import' if meta.get('imported_from') else 'fit-lang'} found that its autoencoder loses "
        f"this scene's language ({got}): relevancy and "
        "selections are unreliable; refit it with an autoencoder trained on scenes like it "
        "(ae-pretrain --init, or --method pca)"
    )


def check_autoencoder(
    ply: Path,
    cloud,
    ae: Path | None = None,
    model=None,
    force: bool = False,
    warn: Callable[[str], None] | None = None,
    sha: str | None = None,
) -> tuple[str | None, bool | None]:
    """The checks of a language PLY (a GaussianCloud or its sidecar) against the autoencoder it is
    decoded with: latents present (:func:`check_field`), the same latent size, and the autoencoder
    the PLY records. Returns (the autoencoder's sha256, whether it is the recorded one: None when
    the PLY records none); (None, None) without ``model`` (latents only: nothing decodes them).
    ``sha``: the autoencoder's weights sha256 when the caller has it (load_autoencoder's metadata).

    A different sha256 means the latents were made in another latent space: a GenlsError unless
    ``force``, in which case ``warn`` (default: warnings.warn) is told and loading continues.
    """
    check_field(ply, cloud, cloud.lang_dim if model is None else model.latent_dim)  # a decoder or a module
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
    msg = (
        f"{ae}: autoencoder sha256 {sha[:12]}… differs from the {recorded[:12]}… recorded in {ply} "
        "(its latents were fitted with another autoencoder)"
    )
    if not force:
        raise GenlsError(msg + "; pass --force to decode them anyway")
    say(msg + "; continuing because of --force")
    return sha, False


def load_field(
    ply: str | Path,
    ae: str | Path,
    device: str = "cpu",
    force: bool = False,
    warn: Callable[[str], None] | None = None,
    sidecar: str | Path | None = None,
    torch_module: bool = False,
) -> LangField:
    """:func:`open_language_field` with the autoencoder required (everything that decodes)."""
    return open_language_field(ply, ae, device, force, warn, sidecar, torch_module)
