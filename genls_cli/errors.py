"""The one exception type that reaches the user as a single line.

Library code raises :class:`GenlsError` for every problem caused by input (a missing file, a
corrupt PLY, a latent size that does not match the autoencoder). The CLI entry point turns it into
``genls: error: <message>`` on stderr and a non-zero exit, without a traceback.
"""

from __future__ import annotations

from pathlib import Path


class GenlsError(Exception):
    """An error the user can fix; its message is shown as one line."""

    exit_code = 2


class Interrupted(GenlsError):
    """Ctrl-C or SIGTERM during a long run, after its state was saved; exits 128 + the signal
    (130, 143) like a shell reports it."""

    @property
    def exit_code(self) -> int:  # type: ignore[override]
        from genls_cli.signals import exit_code

        return exit_code()


def require_file(path: str | Path, what: str = "file") -> Path:
    """Return ``path`` as a Path if it is an existing regular file, else raise GenlsError."""
    p = Path(path)
    if not p.exists():
        raise GenlsError(f"{p}: {what} not found")
    if p.is_dir():
        raise GenlsError(f"{p}: is a directory, expected a {what}")
    return p


def require_dir(path: str | Path, what: str = "directory") -> Path:
    """Return ``path`` as a Path if it is an existing directory, else raise GenlsError."""
    p = Path(path)
    if not p.exists():
        raise GenlsError(f"{p}: {what} not found")
    if not p.is_dir():
        raise GenlsError(f"{p}: is not a directory, expected a {what}")
    return p
