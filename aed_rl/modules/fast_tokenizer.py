"""FAST action tokenizer ``Phi`` (Pertsch et al. 2025; paper Sec. 3.2, App. C.1, C.3).

Turns continuous actions into short, variable-length sequences of ids that
index the Action Experience Dictionary:

1. normalise each dimension with its fitted 1st/99th percentiles to [-1, 1]
   (values outside are clipped);
2. DCT-II (``norm="ortho"``) along time;
3. multiply by ``scale`` and round to integers;
4. flatten row-major: all dimensions at frequency 0, then frequency 1, ...;
5. shift by the fitted minimum and clip to the fitted range (an unseen
   coefficient is clipped, never dropped);
6. BPE (Hugging Face ``tokenizers``) over one symbol per integer.

Step 6 differs from the reference, which wraps a byte-level BPE: its regex
pre-split and UTF-8 bytes make merges depend on the offset value. Here every
integer is one Unicode character and there is no pre-tokenizer, so a merge is
always a merge of whole coefficients.

It works on chunks ``[N, T, D]`` and on the paper's single aggregated
endpoints ``[N, D]`` (``T = 1``, where the DCT is the identity).

Why not TorchRL's :class:`~torchrl.data.vla.ActionTokenizerBase`: that
interface maps each action element to a fixed number of tokens
(``encode(actions) -> tokens``); FAST emits a variable number per sequence and
decoding can fail, so ``encode`` must return a padding mask and ``decode`` a
success flag. Squeezing both into single tensors would hide exactly the
information a caller needs.
"""
from __future__ import annotations

import itertools
import json
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import scipy.fft
import torch
from tokenizers import Tokenizer, models, trainers

__all__ = ["FASTActionTokenizer"]

FORMAT = "aed_rl.FASTActionTokenizer"
FORMAT_VERSION = 1
CONFIG_FILE = "fast_tokenizer.json"
BPE_FILE = "bpe.json"
# Integers are written as characters from the CJK block: 20,992 consecutive
# code points that no normaliser or pre-tokenizer is set to touch.
SYMBOL_BASE = 0x4E00
MAX_SYMBOLS = 0x9FFF - SYMBOL_BASE + 1


def _as_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


class FASTActionTokenizer:
    """Fitted FAST tokenizer: DCT, quantisation and BPE over integer symbols.

    Build one with :meth:`fit` or :meth:`load`; the constructor takes fitted
    state and is not meant to be called directly.

    Attributes:
        time_steps: ``T``, steps per encoded sequence (1 for single endpoints).
        action_dim: ``D``.
        scale: DCT coefficient scale before rounding.
        max_tokens: ``M``; longer encodings are truncated (and then fail to
            decode).
        vocab_size: number of valid ids ``0 .. vocab_size - 1``.
        pad_id: ``vocab_size``, the id written where ``mask`` is False.

    Examples:
        >>> import torch
        >>> endpoints = torch.rand(2000, 4) * 2 - 1          # [N, D]
        >>> tok = FASTActionTokenizer.fit(endpoints, vocab_size=128, max_tokens=8)
        >>> ids, mask = tok.encode(endpoints[:5])            # [5, M], [5, M]
        >>> ids.shape, bool((ids[~mask] == tok.pad_id).all())
        (torch.Size([5, 8]), True)
        >>> decoded, ok = tok.decode(ids, mask)              # [5, D], [5]
        >>> bool(ok.all()), bool((decoded - endpoints[:5]).abs().max() < 0.2)
        (True, True)
    """

    def __init__(
        self,
        *,
        bpe: Tokenizer,
        time_steps: int,
        action_dim: int,
        scale: float,
        max_tokens: int,
        low: np.ndarray,
        high: np.ndarray,
        min_token: int,
        max_token: int,
    ) -> None:
        self._bpe = bpe
        self.time_steps = int(time_steps)
        self.action_dim = int(action_dim)
        self.scale = float(scale)
        self.max_tokens = int(max_tokens)
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.min_token = int(min_token)
        self.max_token = int(max_token)
        self.vocab_size = bpe.get_vocab_size()
        self.pad_id = self.vocab_size
        self._build_expansion_table()

    # ------------------------------------------------------------------ fit
    @classmethod
    def fit(
        cls,
        actions,
        *,
        scale: float = 10.0,
        vocab_size: int = 1024,
        max_tokens: int = 32,
        min_frequency: int = 1,
        quantiles: tuple[float, float] = (0.01, 0.99),
    ) -> "FASTActionTokenizer":
        """Fit normalisation, quantisation range and BPE merges on ``actions``.

        Args:
            actions: ``[N, D]`` single steps (``T = 1``) or ``[N, T, D]``
                chunks; tensor or array.
            scale: DCT coefficient scale (FAST's default 10).
            vocab_size: requested vocabulary; at least the number of integer
                symbols. BPE may stop earlier when no pair repeats, so read
                :attr:`vocab_size` afterwards.
            max_tokens: ``M``, the padded length of :meth:`encode`'s output.
            min_frequency: minimum count of a pair to be merged.
            quantiles: per-dimension quantiles mapped to -1 and 1.

        Deterministic: the same input gives the same tokenizer.
        """
        x = _as_numpy(actions)
        if x.ndim == 2:
            x = x[:, None, :]
        if x.ndim != 3 or x.shape[0] == 0:
            raise ValueError(f"fit expects actions [N, D] or [N, T, D] with N > 0, got shape {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError(f"fit: actions contain non-finite values (shape {x.shape})")
        if scale <= 0 or max_tokens < 1:
            raise ValueError(f"fit: scale must be > 0 and max_tokens >= 1, got {scale}, {max_tokens}")
        _, steps, dim = x.shape
        flat = x.reshape(-1, dim)
        low, high = np.quantile(flat, quantiles[0], axis=0), np.quantile(flat, quantiles[1], axis=0)
        # A constant dimension would divide by zero; give it a unit-width range.
        flat_range = (high - low) < 1e-8
        low, high = np.where(flat_range, low - 0.5, low), np.where(flat_range, low + 0.5, high)

        quantised = _quantise(x, low, high, scale)
        min_token, max_token = int(quantised.min()), int(quantised.max())
        alphabet = max_token - min_token + 1
        if alphabet > MAX_SYMBOLS:
            raise ValueError(f"fit: {alphabet} integer symbols exceed {MAX_SYMBOLS}; lower `scale`")
        if vocab_size < alphabet:
            raise ValueError(
                f"fit: vocab_size={vocab_size} is smaller than the {alphabet} integer symbols "
                f"(range {min_token}..{max_token} at scale {scale}); raise vocab_size or lower scale"
            )
        bpe = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            min_frequency=min_frequency,
            show_progress=False,
            initial_alphabet=[chr(SYMBOL_BASE + i) for i in range(alphabet)],
            limit_alphabet=alphabet,
        )
        words = _to_strings(quantised - min_token)
        bpe.train_from_iterator(words, trainer=trainer, length=len(words))
        return cls(bpe=bpe, time_steps=steps, action_dim=dim, scale=scale, max_tokens=max_tokens,
                   low=low, high=high, min_token=min_token, max_token=max_token)

    # --------------------------------------------------------------- encode
    def encode(self, actions) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokenize ``actions``.

        Args:
            actions: ``[..., D]`` when ``T = 1``, else ``[..., T, D]``.

        Returns:
            ``ids: long [..., M]`` padded with :attr:`pad_id`, and
            ``mask: bool [..., M]``, True on real ids. Sequences longer than
            ``M`` are truncated with a warning; they do not decode. An empty
            batch (``[0, ..., D]``) gives empty ids.

        Raises:
            ValueError: a wrong trailing shape, or non-finite values.
        """
        x = _as_numpy(actions)
        lead = self._check_shape(x.shape)
        if x.size == 0:  # an empty batch: empty ids, as decode takes them
            shape = (*lead, self.max_tokens)
            return torch.full(shape, self.pad_id, dtype=torch.int64), torch.zeros(shape, dtype=torch.bool)
        if not np.isfinite(x).all():
            raise ValueError(f"encode: actions contain non-finite values (shape {x.shape})")
        x = x.reshape(-1, self.time_steps, self.action_dim)
        symbols = np.clip(_quantise(x, self.low, self.high, self.scale), self.min_token, self.max_token)
        symbols -= self.min_token
        # Real action data repeats a lot (aggregated endpoints especially):
        # run BPE once per distinct sequence.
        unique, inverse = np.unique(symbols, axis=0, return_inverse=True)
        ids, lengths = self._encode_unique(unique)
        ids, lengths = ids[inverse.reshape(-1)], lengths[inverse.reshape(-1)]
        if (lengths > self.max_tokens).any():
            warnings.warn(
                f"FASTActionTokenizer.encode: {(lengths > self.max_tokens).sum()} sequence(s) need more than "
                f"max_tokens={self.max_tokens} ids and were truncated; they will not decode",
                stacklevel=2,
            )
        mask = np.arange(self.max_tokens) < lengths[:, None]
        shape = (*lead, self.max_tokens)
        return torch.from_numpy(ids).reshape(shape), torch.from_numpy(mask).reshape(shape)

    def _encode_unique(self, symbols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        encodings = self._bpe.encode_batch_fast(_to_strings(symbols), add_special_tokens=False)
        id_lists = [e.ids for e in encodings]
        lengths = np.fromiter(map(len, id_lists), dtype=np.int64, count=len(id_lists))
        width = max(int(lengths.max(initial=0)), self.max_tokens)
        ids = np.full((len(id_lists), width), self.pad_id, dtype=np.int64)
        ids[np.arange(width) < lengths[:, None]] = np.fromiter(
            itertools.chain.from_iterable(id_lists), dtype=np.int64, count=int(lengths.sum())
        )
        return ids[:, : self.max_tokens], lengths

    # --------------------------------------------------------------- decode
    def decode(self, ids, mask) -> tuple[torch.Tensor, torch.Tensor]:
        """Invert :meth:`encode`.

        Args:
            ids: ``long [..., M']`` and ``mask: bool [..., M']`` (any ``M'``).

        Returns:
            ``actions: float32 [..., D]`` (``[..., T, D]`` when ``T > 1``) and
            ``ok: bool [...]``. A sequence that does not expand to exactly
            ``T * D`` coefficients, or holds an unknown id, has ``ok = False``
            and NaN actions -- never silent zeros.
        """
        ids = torch.as_tensor(ids).cpu().numpy()
        mask = torch.as_tensor(mask).cpu().numpy()
        if ids.shape != mask.shape or ids.ndim < 1:
            raise ValueError(f"decode: ids {ids.shape} and mask {mask.shape} must have the same shape [..., M]")
        if not np.issubdtype(ids.dtype, np.integer) or mask.dtype != np.bool_:
            raise TypeError(f"decode: ids must be integers and mask bool, got {ids.dtype} and {mask.dtype}")
        lead, width = ids.shape[:-1], ids.shape[-1]
        ids, mask = ids.reshape(-1, width), mask.reshape(-1, width)
        known = (ids >= 0) & (ids < self.vocab_size)
        safe = np.where(mask & known, ids, self.pad_id)
        size = self.time_steps * self.action_dim
        lengths = self._expansion_length[safe]
        ok = (lengths.sum(-1) == size) & (known | ~mask).all(-1)

        out = np.full((ids.shape[0], self.time_steps, self.action_dim), np.nan)
        if ok.any():
            tokens = safe[ok]
            expanded = self._expansion[tokens]                    # [n, M', S]
            valid = np.arange(expanded.shape[-1]) < lengths[ok][..., None]
            symbols = expanded[valid].reshape(-1, self.time_steps, self.action_dim)
            coeffs = (symbols + self.min_token) / self.scale
            normalised = scipy.fft.idct(coeffs, axis=1, norm="ortho")
            out[ok] = (normalised + 1.0) / 2.0 * (self.high - self.low) + self.low
        shape = (*lead, self.action_dim) if self.time_steps == 1 else (*lead, self.time_steps, self.action_dim)
        return torch.from_numpy(out.astype(np.float32)).reshape(shape), torch.from_numpy(ok).reshape(lead)

    def _build_expansion_table(self) -> None:
        """``_expansion[id]``: the symbols an id stands for; PAD expands to none."""
        vocab = self._bpe.get_vocab()
        longest = max(map(len, vocab))
        self._expansion = np.zeros((self.vocab_size + 1, longest), dtype=np.int64)
        self._expansion_length = np.zeros(self.vocab_size + 1, dtype=np.int64)
        for token, index in vocab.items():
            codes = [ord(c) - SYMBOL_BASE for c in token]
            self._expansion[index, : len(codes)] = codes
            self._expansion_length[index] = len(codes)

    def _check_shape(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        tail = (self.action_dim,) if self.time_steps == 1 else (self.time_steps, self.action_dim)
        if len(shape) < len(tail) or tuple(shape[-len(tail):]) != tail:
            layout = "[..., D]" if self.time_steps == 1 else "[..., T, D]"
            raise ValueError(f"encode: actions must be {layout} with trailing shape {tail}, got {tuple(shape)}")
        return tuple(shape[: len(shape) - len(tail)])

    # ------------------------------------------------------------ save/load
    def state_dict(self) -> dict:
        """JSON-serialisable state (fits in a ``weights_only`` checkpoint)."""
        return {
            "format": FORMAT, "format_version": FORMAT_VERSION,
            "time_steps": self.time_steps, "action_dim": self.action_dim, "scale": self.scale,
            "max_tokens": self.max_tokens, "low": self.low.tolist(), "high": self.high.tolist(),
            "min_token": self.min_token, "max_token": self.max_token, "vocab_size": self.vocab_size,
            "symbol_base": SYMBOL_BASE, "bpe": self._bpe.to_str(),
        }

    @classmethod
    def from_state_dict(cls, state: dict, *, source: str = "state dict") -> "FASTActionTokenizer":
        if not isinstance(state, dict) or state.get("format") != FORMAT:
            raise ValueError(f"{source} is not a saved FASTActionTokenizer (format marker {FORMAT!r} missing)")
        if state.get("format_version") != FORMAT_VERSION or state.get("symbol_base") != SYMBOL_BASE:
            raise ValueError(f"{source}: unsupported format_version {state.get('format_version')!r} "
                             f"(this aed_rl reads {FORMAT_VERSION})")
        try:
            bpe = Tokenizer.from_str(state["bpe"])
            tok = cls(bpe=bpe, time_steps=state["time_steps"], action_dim=state["action_dim"],
                      scale=state["scale"], max_tokens=state["max_tokens"], low=state["low"],
                      high=state["high"], min_token=state["min_token"], max_token=state["max_token"])
        except Exception as err:  # tokenizers raises its own exception types
            raise ValueError(f"{source}: corrupted FASTActionTokenizer state ({err})") from err
        if tok.vocab_size != state["vocab_size"] or tok.low.shape != (tok.action_dim,):
            raise ValueError(f"{source}: inconsistent state (vocab_size {tok.vocab_size} vs "
                             f"{state['vocab_size']}, low shape {tok.low.shape})")
        return tok

    def save(self, directory: str | os.PathLike) -> Path:
        """Write ``fast_tokenizer.json`` (config) and ``bpe.json`` (merges).

        Each file is written to a temporary name and renamed; the config goes
        last, so a directory interrupted mid-save never loads.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        state = self.state_dict()
        bpe = state.pop("bpe")
        for name, text in ((BPE_FILE, bpe), (CONFIG_FILE, json.dumps(state, indent=1))):
            fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{name}.")
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.replace(tmp, directory / name)
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike) -> "FASTActionTokenizer":
        """Load what :meth:`save` wrote; refuses anything else with a clear error."""
        directory = Path(directory)
        config, bpe = directory / CONFIG_FILE, directory / BPE_FILE
        for path in (config, bpe):
            if not path.is_file():
                raise FileNotFoundError(f"{path} not found: {directory} holds no saved FASTActionTokenizer")
        parsed = {}
        for path in (config, bpe):
            try:
                parsed[path] = json.loads(path.read_text())
            except (UnicodeDecodeError, json.JSONDecodeError) as err:
                raise ValueError(f"{path} is not valid JSON ({err}): a truncated or overwritten file") from err
        state = parsed[config]
        if isinstance(state, dict):
            state["bpe"] = bpe.read_text()
        return cls.from_state_dict(state, source=str(config))

    def __repr__(self) -> str:
        return (f"FASTActionTokenizer(T={self.time_steps}, D={self.action_dim}, scale={self.scale}, "
                f"vocab_size={self.vocab_size}, max_tokens={self.max_tokens})")


def _quantise(x: np.ndarray, low: np.ndarray, high: np.ndarray, scale: float) -> np.ndarray:
    """``[N, T, D]`` actions -> ``int64 [N, T * D]`` rounded DCT coefficients, frequency-major."""
    normalised = np.clip(2.0 * (x - low) / (high - low) - 1.0, -1.0, 1.0)
    coeffs = scipy.fft.dct(normalised, axis=1, norm="ortho")
    return np.rint(coeffs * scale).astype(np.int64).reshape(x.shape[0], -1)


def _to_strings(symbols: np.ndarray) -> list[str]:
    """``int [N, S]`` symbols in ``[0, MAX_SYMBOLS)`` -> N strings of S characters."""
    codes = np.ascontiguousarray(symbols + SYMBOL_BASE, dtype="<u4")
    return codes.view(f"<U{codes.shape[1]}").reshape(-1).tolist()
