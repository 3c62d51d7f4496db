"""Checks of fit-lang and query options that need no torch, so bad flags fail in milliseconds."""

from __future__ import annotations

from collections.abc import Sequence

from genls_cli.choices import LEVELS
from genls_cli.errors import GenlsError


def parse_levels(text: str) -> tuple[str, ...]:
    """'s,m,l' -> ('s', 'm', 'l'), in the canonical order; a one-line error for anything else."""
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    bad = [t for t in items if t not in LEVELS]
    if not items or bad or len(set(items)) != len(items):
        what = f"unknown level {bad[0]!r}" if bad else "expected distinct levels"
        raise GenlsError(f"--levels {text}: {what}; choose among s, m, l (e.g. s,m,l)")
    return tuple(lv for lv in LEVELS if lv in items)


def parse_views(text: str | None) -> list[str] | None:
    """--views: a comma list of image names or stems; None (every view) for all, ALL or nothing."""
    names = [v.strip() for v in str(text or "").split(",") if v.strip()]
    return None if not names or [n.lower() for n in names] == ["all"] else names


def utf8_text(text: str, what: str) -> str:
    """``text`` if it is valid Unicode; one error naming ``what`` and the bytes otherwise. Python
    turns argv (and genls's stdin) bytes that are not UTF-8 into lone surrogates, which no encoder
    takes: a terminal in another encoding (Latin-1 'théière') would end in a traceback."""
    bad = [c for c in text if "\ud800" <= c <= "\udfff"]
    if bad:
        raw = bytes(ord(c) - 0xDC00 for c in bad if ord(c) >= 0xDC80)
        shown = f" (bytes {raw[:8].hex(' ')})" if raw else ""
        raise GenlsError(
            f"{what} is not valid UTF-8{shown}: write it in UTF-8 "
            "(a terminal in another encoding: iconv -f latin1 -t utf-8)"
        )
    return text


def clean_text(text: str) -> str:
    """A query or negative phrase as genls encodes it: each run of white space one space, no
    white space at either end."""
    return " ".join(str(text).split())


def check_queries(texts: Sequence[str]) -> None:
    """An empty (or all white space) query, or one that is not valid UTF-8, is an error naming its
    position; so is none at all."""
    for i, t in enumerate(texts):
        if not utf8_text(str(t), f"query {i + 1}").split():
            raise GenlsError(f'query {i + 1} is empty: give a non-empty text, e.g. "red teapot"')
    if not texts:
        raise GenlsError("no query text given (pass TEXT arguments or --stdin)")


def clean_queries(texts: Sequence[str]) -> list[str]:
    """The queries cleaned (:func:`clean_text`), after :func:`check_queries`."""
    check_queries(texts)
    return [clean_text(t) for t in texts]
