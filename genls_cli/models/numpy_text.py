"""CLIP's text tower and tokenizer as numpy arrays: a new query text encoded without torch.

A later ``genls query`` with a text the embedding store lacks used to load CLIP: ``import torch``
and ``open_clip`` (with torchvision) cost about 3.5 s of a 2-core machine before the first token,
more than the rest of the query. So the first time a process holds the CLIP model on the CPU in
float32 (the query's CLIP child), it writes the text tower's weights to the query cache
(:func:`export_text_tower`), and later queries encode new texts with :class:`NumpyTextTower`:

* the tokenizer is CLIP's byte-level BPE (open_clip's ``SimpleTokenizer`` with its default
  "lower" cleaning: ftfy, HTML unescaping, whitespace, lower case), read from open_clip's own
  merges file without importing open_clip;
* the tower is the standard CLIP text transformer: token and position embeddings, pre-LayerNorm
  blocks of causal multi-head attention and a GELU (or QuickGELU) MLP, the final LayerNorm, the
  end-of-text token's row times the text projection. The mask is causal and the pooled row is
  the end-of-text token's, so the positions after it never reach the output: each text runs
  only up to its end-of-text token (4 tokens for "ramen bowl", not 77).

A tower is written only after it gives open_clip's own embeddings of probe texts to within 1e-5
(and the tokenizer its tokens): any other text tower (another tokenizer, scaled cosine attention,
layer scale, a model open_clip builds differently) keeps loading CLIP.
"""

from __future__ import annotations

import gzip
import html
import json
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path

import numpy as np

FORMAT = 1
PROBES = ("a photo of a ramen bowl", "Teapot LID", "naïve café, 3 crêpes & 2 bowls!", "x" * 400, "")
TOLERANCE = 1e-5  # on the unit embeddings of PROBES, against open_clip's


# ---------------------------------------------------------------------------- tokenizer


@lru_cache
def _byte_symbols() -> dict[int, str]:
    """CLIP's reversible map from the 256 byte values to printable unicode characters."""
    keep = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    extra = [b for b in range(256) if b not in keep]
    return {**{b: chr(b) for b in keep}, **{b: chr(256 + i) for i, b in enumerate(extra)}}


def merges_file() -> Path | None:
    """open_clip's BPE merges (``bpe_simple_vocab_16e6.txt.gz``), found without importing it."""
    import importlib.util

    spec = importlib.util.find_spec("open_clip")
    if spec is None or not spec.submodule_search_locations:
        return None
    p = Path(list(spec.submodule_search_locations)[0]) / "bpe_simple_vocab_16e6.txt.gz"
    return p if p.is_file() else None


class ClipTokenizer:
    """CLIP's byte-level BPE tokenizer: ``ids(text)`` = [start] + BPE tokens + [end], cut to the
    context length with the end token kept last."""

    N_MERGES = 49152 - 256 - 2

    def __init__(self, merges_path: str | Path, context_length: int = 77) -> None:
        import ftfy  # noqa: F401  (open_clip's own dependencies: missing ones fail here, at load)
        import regex

        lines = gzip.open(merges_path).read().decode("utf-8").split("\n")[1 : self.N_MERGES + 1]
        merges = [tuple(line.split()) for line in lines]
        symbols = list(_byte_symbols().values())
        vocab = symbols + [s + "</w>" for s in symbols] + ["".join(m) for m in merges]
        vocab += ["<start_of_text>", "<end_of_text>"]
        self.ids_of = {tok: i for i, tok in enumerate(vocab)}
        self.rank = {m: i for i, m in enumerate(merges)}
        self.start, self.end = self.ids_of["<start_of_text>"], self.ids_of["<end_of_text>"]
        self.context_length = context_length
        self.vocab_size = len(vocab)
        self._words: dict[str, list[int]] = {}
        self._pattern = regex.compile(
            r"<start_of_text>|<end_of_text>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]"
            r"|[^\s\p{L}\p{N}]+",
            regex.IGNORECASE,
        )

    @staticmethod
    def clean(text: str) -> str:
        import ftfy

        text = html.unescape(html.unescape(ftfy.fix_text(text))).strip()
        return " ".join(text.split()).lower()

    def _bpe(self, word: str) -> list[int]:
        """The token ids of one pre-token (its bytes as symbols): merge the best-ranked adjacent
        pair everywhere it occurs, until no pair is a merge."""
        if word in ("<start_of_text>", "<end_of_text>"):
            return [self.ids_of[word]]
        if word not in self._words:
            parts = [*word[:-1], word[-1] + "</w>"]
            while len(parts) > 1:
                pairs = {(a, b) for a, b in zip(parts, parts[1:])}
                best = min(pairs, key=lambda p: self.rank.get(p, float("inf")))
                if best not in self.rank:
                    break
                merged, i = [], 0
                while i < len(parts):
                    if i < len(parts) - 1 and (parts[i], parts[i + 1]) == best:
                        merged.append(parts[i] + parts[i + 1])
                        i += 2
                    else:
                        merged.append(parts[i])
                        i += 1
                parts = merged
            self._words[word] = [self.ids_of[p] for p in parts]
        return self._words[word]

    def ids(self, text: str) -> list[int]:
        sym = _byte_symbols()
        out = [self.start]
        for token in self._pattern.findall(self.clean(text)):
            out += self._bpe("".join(sym[b] for b in token.encode("utf-8")))
        out.append(self.end)
        if len(out) > self.context_length:
            out = out[: self.context_length]
            out[-1] = self.end
        return out


# ---------------------------------------------------------------------------- text tower


def _erf(x: np.ndarray) -> np.ndarray:
    """erf to 1.5e-7 (Abramowitz and Stegun 7.1.26), in float64: GELU's erf without importing
    scipy (0.27 s, as long as the rest of a new text's encoding)."""
    a = np.abs(x.astype(np.float64))
    t = 1.0 / (1.0 + 0.3275911 * a)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    return (np.sign(x) * (1.0 - poly * np.exp(-a * a))).astype(np.float32)


def _layer_norm(x: np.ndarray, w: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


class NumpyTextTower:
    """The text tower's arrays (memory-mapped from the folder :func:`export_text_tower` wrote)."""

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict, tokenizer: ClipTokenizer) -> None:
        self.a, self.meta, self.tokenizer = arrays, meta, tokenizer
        self.heads, self.layers, self.eps = int(meta["heads"]), int(meta["layers"]), float(meta["eps"])

    @classmethod
    def load(cls, folder: str | Path) -> NumpyTextTower:
        """Raises OSError / ValueError / KeyError for a folder that is not a whole tower."""
        folder = Path(folder)
        meta = json.loads((folder / "manifest.json").read_text())
        if meta.get("format") != FORMAT:
            raise ValueError("another format")
        arrays = {p.stem: np.load(p, mmap_mode="r", allow_pickle=False) for p in folder.glob("*.npy")}
        if set(arrays) != set(meta["arrays"]):
            raise ValueError("arrays missing")
        merges = merges_file()
        if merges is None:
            raise OSError("open_clip's BPE merges file is not installed")
        tok = ClipTokenizer(merges, int(meta["context_length"]))
        if tok.vocab_size != arrays["token_embedding"].shape[0]:
            raise ValueError("vocabulary size")
        _check_shapes(arrays, int(meta["layers"]), tok.context_length)
        return cls(arrays, meta, tok)

    def _act(self, x: np.ndarray) -> np.ndarray:
        if self.meta["act"] == "quick_gelu":
            return x / (1.0 + np.exp(-1.702 * x))
        return 0.5 * x * (1.0 + _erf(x / np.sqrt(2.0)))

    def embed(self, ids: Sequence[int]) -> np.ndarray:
        """(D,) float32: the tower's output for one token sequence (not normalised)."""
        a, ids = self.a, list(ids)
        n = ids.index(max(ids)) + 1  # up to the end-of-text token (the highest id), which is pooled
        x = (np.asarray(a["token_embedding"][ids[:n]], np.float32) + a["positional_embedding"][:n]).astype(np.float32)
        causal = np.triu(np.full((n, n), -np.inf, np.float32), 1)
        for i in range(self.layers):
            p = f"block{i}."
            h = _layer_norm(x, a[p + "ln_1_w"], a[p + "ln_1_b"], self.eps)
            q, k, v = np.split(h @ a[p + "in_proj_wt"] + a[p + "in_proj_b"], 3, axis=-1)
            d = q.shape[-1] // self.heads
            q, k, v = (t.reshape(n, self.heads, d).transpose(1, 0, 2) for t in (q, k, v))
            att = q @ k.transpose(0, 2, 1) / np.sqrt(d) + causal
            att = np.exp(att - att.max(-1, keepdims=True))
            att /= att.sum(-1, keepdims=True)
            o = (att @ v).transpose(1, 0, 2).reshape(n, -1)
            x = x + o @ a[p + "out_proj_wt"] + a[p + "out_proj_b"]
            h = _layer_norm(x, a[p + "ln_2_w"], a[p + "ln_2_b"], self.eps)
            x = x + self._act(h @ a[p + "c_fc_wt"] + a[p + "c_fc_b"]) @ a[p + "c_proj_wt"] + a[p + "c_proj_b"]
        x = _layer_norm(x[n - 1], a["ln_final_w"], a["ln_final_b"], self.eps)
        out = x @ a["text_projection"]
        if "text_projection_b" in a:
            out = out + a["text_projection_b"]
        return out.astype(np.float32)

    def encode_text(self, texts: Sequence[str], normalize_in: str = "float32") -> np.ndarray:
        """(n, D) unit float32 embeddings, as :meth:`genls_cli.models.clip.ClipEncoder.encode_text`
        gives them on the CPU in float32 (to float32 rounding). Only "float32" normalisation."""
        if normalize_in != "float32":
            raise ValueError("the numpy text tower normalises in float32 only")
        dim = self.a["text_projection"].shape[1]
        emb = (
            np.stack([self.embed(self.tokenizer.ids(str(t))) for t in texts])
            if len(texts)
            else np.zeros((0, dim), np.float32)
        )
        return (emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _check_shapes(a: dict[str, np.ndarray], layers: int, context_length: int) -> None:
    """ValueError unless the arrays fit one text transformer of ``layers`` blocks (float32)."""
    V, W = a["token_embedding"].shape
    M = a["block0.c_fc_b"].shape[0] if layers else 0
    want = {
        "token_embedding": (V, W),
        "positional_embedding": (context_length, W),
        "ln_final_w": (W,),
        "ln_final_b": (W,),
    }
    for i in range(layers):
        p = f"block{i}."
        want.update(
            {
                p + "ln_1_w": (W,),
                p + "ln_1_b": (W,),
                p + "ln_2_w": (W,),
                p + "ln_2_b": (W,),
                p + "in_proj_wt": (W, 3 * W),
                p + "in_proj_b": (3 * W,),
                p + "out_proj_wt": (W, W),
                p + "out_proj_b": (W,),
                p + "c_fc_wt": (W, M),
                p + "c_fc_b": (M,),
                p + "c_proj_wt": (M, W),
                p + "c_proj_b": (W,),
            }
        )
    proj = a["text_projection"]
    bad = [k for k, shape in want.items() if a[k].shape != shape or a[k].dtype != np.float32]
    if bad or proj.ndim != 2 or proj.shape[0] != W or proj.dtype != np.float32:
        raise ValueError(f"text tower arrays of the wrong shape: {', '.join(bad) or 'text_projection'}")


def tower_arrays(clip) -> tuple[dict[str, np.ndarray], dict] | None:
    """(arrays, metadata) of a :class:`genls_cli.models.clip.ClipEncoder`'s text tower when it is
    the standard CLIP one on the CPU in float32 with CLIP's tokenizer, else None."""
    import torch

    m, tok = clip.model, clip.tokenizer
    blocks = getattr(getattr(m, "transformer", None), "resblocks", None)
    if (
        clip.device != "cpu"
        or clip.dtype != torch.float32
        or blocks is None
        or getattr(m, "text_pool_type", "argmax") != "argmax"
        or getattr(m, "attn_mask", None) is None
        or type(tok).__name__ != "SimpleTokenizer"
        or getattr(tok, "reduction_fn", None) is not None
        or getattr(getattr(tok, "clean_fn", None), "__name__", "") != "_clean_lower"
    ):
        return None
    sd = {k: v.detach().float().cpu().numpy() for k, v in m.state_dict().items() if not k.startswith("visual.")}
    acts = {
        (type(b.mlp[1]).__name__, getattr(b.mlp[1], "approximate", "none")) if len(b.mlp) == 3 else None for b in blocks
    }
    eps = {float(getattr(b.ln_1, "eps", -1)) for b in blocks}
    if acts not in ({("GELU", "none")}, {("QuickGELU", "none")}) or len(eps) != 1:  # erf GELU or QuickGELU
        return None
    act = "quick_gelu" if acts == {("QuickGELU", "none")} else "gelu"
    arrays = {
        "token_embedding": sd["token_embedding.weight"],
        "positional_embedding": sd["positional_embedding"],
        "ln_final_w": sd["ln_final.weight"],
        "ln_final_b": sd["ln_final.bias"],
    }
    proj = m.text_projection
    if isinstance(proj, torch.nn.Linear):
        arrays["text_projection"] = sd["text_projection.weight"].T
        if proj.bias is not None:
            arrays["text_projection_b"] = sd["text_projection.bias"]
    else:
        arrays["text_projection"] = sd["text_projection"]
    for i in range(len(blocks)):
        src, dst = f"transformer.resblocks.{i}.", f"block{i}."
        try:
            for name, key in (("ln_1", "ln_1"), ("ln_2", "ln_2")):
                arrays[dst + name + "_w"], arrays[dst + name + "_b"] = (
                    sd[src + key + ".weight"],
                    sd[src + key + ".bias"],
                )
            for name, key in (
                ("in_proj", "attn.in_proj"),
                ("out_proj", "attn.out_proj"),
                ("c_fc", "mlp.c_fc"),
                ("c_proj", "mlp.c_proj"),
            ):
                w = sd[src + key + "_weight"] if name == "in_proj" else sd[src + key + ".weight"]
                b = sd[src + key + "_bias"] if name == "in_proj" else sd[src + key + ".bias"]
                arrays[dst + name + "_wt"], arrays[dst + name + "_b"] = np.ascontiguousarray(w.T), b
        except KeyError:
            return None
    heads = getattr(blocks[0].attn, "num_heads", None)
    if heads is None:
        return None
    meta = {
        "format": FORMAT,
        "heads": int(heads),
        "layers": len(blocks),
        "eps": eps.pop(),
        "act": act,
        "context_length": int(getattr(tok, "context_length", 77) or 77),
        "arrays": sorted(arrays),
    }
    return arrays, meta


def export_text_tower(clip, where: str | Path) -> bool:
    """Write ``clip``'s text tower to the folder ``where`` when it is one :class:`NumpyTextTower`
    reproduces: open_clip's embeddings and tokens of :data:`PROBES` (to :data:`TOLERANCE`).
    Returns whether it was written."""
    from genls_cli.formats.atomic import write_array_folder

    got = tower_arrays(clip)
    merges = merges_file()
    if got is None or merges is None:
        return False
    arrays, meta = got
    tower = NumpyTextTower(arrays, meta, ClipTokenizer(merges, meta["context_length"]))
    theirs = clip.tokenizer(list(PROBES)).numpy()
    for row, text in zip(theirs, PROBES):
        mine = tower.tokenizer.ids(text)
        if list(row[: len(mine)]) != mine or row[len(mine) :].any():
            return False
    if float(np.abs(tower.encode_text(PROBES) - clip.encode_text(PROBES)).max()) > TOLERANCE:
        return False
    write_array_folder(where, arrays, meta)
    return True
