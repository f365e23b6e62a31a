"""A pretrained FAST tokenizer in the Hugging Face processor layout (what FAST+ ships), used as it is.

The directory holds ``processor_config.json`` (``scale``, ``min_token``, ``vocab_size``; written by the
``UniversalActionProcessor`` of Pertsch et al. 2025) and ``tokenizer.json`` (a byte-level BPE of the
``tokenizers`` library). Encoding a sequence ``[T, D]``:

1. DCT-II along time (``norm="ortho"``; ``T = 1``: the identity), times ``scale``, rounded;
2. flattened frequency-major (all dimensions at frequency 0, then 1, ...), ``min_token`` subtracted,
   negatives clipped to 0, each integer one character (``chr``);
3. the byte-level BPE's ids of that string.

Unlike :class:`~aed_rl.modules.FASTActionTokenizer` nothing is fitted or normalised here: the inputs are
expected in ``[-1, 1]`` (the policy's normalised actions) and the coefficients go to the BPE unclipped
above. Decoding reverses the three steps; a sequence that does not expand to ``T * D`` coefficients fails
(``ok`` False, NaN actions). Only the ``tokenizers`` library is needed, not ``transformers``, and no
file is downloaded: the user brings the directory.
"""
from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import scipy.fft
import torch
from tokenizers import Tokenizer

from aed_rl.modules.fast_tokenizer import FASTActionTokenizer

__all__ = ["PretrainedFASTTokenizer", "load_action_tokenizer", "action_tokenizer_from_state"]

FORMAT = "aed_rl.PretrainedFASTTokenizer"
FORMAT_VERSION = 1
PROCESSOR_CONFIG = "processor_config.json"
TOKENIZER_FILE = "tokenizer.json"


class PretrainedFASTTokenizer:
    """FAST's DCT and quantisation with a pretrained byte-level BPE; :class:`FASTActionTokenizer`'s interface
    (``encode`` -> ids and mask ``[..., M]``, ``decode`` -> actions and ``ok``).

    Build one with :meth:`from_pretrained` (a Hugging Face processor directory) or :meth:`from_state_dict`.

    Attributes:
        time_steps: ``T`` of each encoded sequence (1: single endpoints ``[..., D]``).
        action_dim: ``D``. scale, min_token: the processor's. max_tokens: ``M``.
        vocab_size: the BPE's ids ``0 .. vocab_size - 1``; pad_id: ``vocab_size``.
    """

    def __init__(self, *, bpe: Tokenizer, time_steps: int, action_dim: int, scale: float, min_token: int,
                 max_tokens: int) -> None:
        self._bpe = bpe
        self.time_steps, self.action_dim = int(time_steps), int(action_dim)
        self.scale, self.min_token, self.max_tokens = float(scale), int(min_token), int(max_tokens)
        self.vocab_size = bpe.get_vocab_size()
        self.pad_id = self.vocab_size

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, *, time_steps: int, action_dim: int,
                        max_tokens: int) -> "PretrainedFASTTokenizer":
        """The tokenizer saved in ``directory`` (``processor_config.json`` and ``tokenizer.json``).

        Raises:
            FileNotFoundError: a file is missing. ValueError: a file is not valid JSON, lacks ``scale`` or
                ``min_token``, or its ``action_dim`` / ``time_horizon`` differ from the ones asked for.
        """
        directory = Path(directory)
        for name in (PROCESSOR_CONFIG, TOKENIZER_FILE):
            if not (directory / name).is_file():
                raise FileNotFoundError(f"{directory / name} not found: {directory} is not a FAST processor "
                                        f"directory ({PROCESSOR_CONFIG} and {TOKENIZER_FILE})")
        try:
            config = json.loads((directory / PROCESSOR_CONFIG).read_text())
            bpe = Tokenizer.from_file(str(directory / TOKENIZER_FILE))
        except Exception as err:  # json and tokenizers raise their own types
            raise ValueError(f"{directory}: unreadable FAST processor files ({err})") from err
        missing = [key for key in ("scale", "min_token") if not isinstance(config.get(key), (int, float))]
        if missing:
            raise ValueError(f"{directory / PROCESSOR_CONFIG}: no numeric {missing}")
        for key, value in (("action_dim", action_dim), ("time_horizon", time_steps)):
            if config.get(key) not in (None, value):
                raise ValueError(f"{directory / PROCESSOR_CONFIG}: {key}={config[key]}, this run's is {value}")
        return cls(bpe=bpe, time_steps=time_steps, action_dim=action_dim, scale=config["scale"],
                   min_token=config["min_token"], max_tokens=max_tokens)

    def _strings(self, x: np.ndarray) -> list[str]:
        coeffs = np.around(scipy.fft.dct(x, axis=1, norm="ortho") * self.scale).reshape(len(x), -1)
        return ["".join(map(chr, row)) for row in np.maximum(coeffs - self.min_token, 0).astype(np.int64)]

    def encode(self, actions) -> tuple[torch.Tensor, torch.Tensor]:
        """``actions [..., D]`` (``T = 1``) or ``[..., T, D]`` -> ``ids: long [..., M]`` padded with
        :attr:`pad_id`, ``mask: bool [..., M]`` (longer encodings truncated, with a warning)."""
        x = torch.as_tensor(actions).detach().cpu().double().numpy()
        tail = (self.action_dim,) if self.time_steps == 1 else (self.time_steps, self.action_dim)
        if x.ndim < len(tail) or x.shape[x.ndim - len(tail):] != tail:
            raise ValueError(f"encode: actions must have trailing shape {tail}, got {tuple(x.shape)}")
        if not np.isfinite(x).all():
            raise ValueError(f"encode: actions contain non-finite values (shape {x.shape})")
        lead = x.shape[: x.ndim - len(tail)]
        strings = self._strings(x.reshape(-1, self.time_steps, self.action_dim))
        unique = sorted(set(strings))  # real histories repeat: run the BPE once per distinct sequence
        encodings = [e.ids for e in self._bpe.encode_batch(unique, add_special_tokens=False)]
        lossy = sum(self._bpe.decode(e, skip_special_tokens=False) != u for u, e in zip(unique, encodings))
        if lossy:  # the BPE drops characters outside its alphabet without a word
            warnings.warn(f"PretrainedFASTTokenizer.encode: {lossy} distinct sequence(s) hold coefficients outside "
                          "the tokenizer's alphabet (actions far outside [-1, 1]?); their ids lose them and will "
                          "not decode", stacklevel=2)
        ids = np.full((len(unique), self.max_tokens), self.pad_id, dtype=np.int64)
        lengths = np.array([len(e) for e in encodings], dtype=np.int64)
        for i, encoding in enumerate(encodings):
            ids[i, : min(len(encoding), self.max_tokens)] = encoding[: self.max_tokens]
        if (lengths > self.max_tokens).any():
            warnings.warn(f"PretrainedFASTTokenizer.encode: {(lengths > self.max_tokens).sum()} distinct sequence(s) "
                          f"need more than max_tokens={self.max_tokens} ids and were truncated; they will not decode",
                          stacklevel=2)
        index = {u: i for i, u in enumerate(unique)}
        rows = np.fromiter((index[s] for s in strings), dtype=np.int64, count=len(strings))
        mask = np.arange(self.max_tokens) < lengths[rows, None]
        shape = (*lead, self.max_tokens)
        return torch.from_numpy(ids[rows]).reshape(shape), torch.from_numpy(mask).reshape(shape)

    def decode(self, ids, mask) -> tuple[torch.Tensor, torch.Tensor]:
        """Invert :meth:`encode`: ``ids, mask [..., M']`` -> ``actions float32 [..., D]`` (``[..., T, D]``)
        and ``ok: bool [...]``; a sequence of unknown ids or of another length than ``T * D`` coefficients
        fails with NaN actions."""
        ids, mask = torch.as_tensor(ids), torch.as_tensor(mask)
        if ids.shape != mask.shape or ids.ndim < 1:
            raise ValueError(f"decode: ids {tuple(ids.shape)} and mask {tuple(mask.shape)} must have one shape [..., M]")
        lead = ids.shape[:-1]
        flat_ids, flat_mask = ids.reshape(-1, ids.shape[-1]), mask.reshape(-1, ids.shape[-1])
        size = self.time_steps * self.action_dim
        out = np.full((len(flat_ids), self.time_steps, self.action_dim), np.nan)
        ok = np.zeros(len(flat_ids), dtype=bool)
        for i, (row, keep) in enumerate(zip(flat_ids.tolist(), flat_mask.tolist())):
            tokens = [t for t, k in zip(row, keep) if k]
            if not all(0 <= t < self.vocab_size for t in tokens):
                continue
            codes = np.array([ord(c) for c in self._bpe.decode(tokens, skip_special_tokens=False)], dtype=np.int64)
            if len(codes) != size:
                continue
            coeffs = (codes + self.min_token).reshape(self.time_steps, self.action_dim) / self.scale
            out[i], ok[i] = scipy.fft.idct(coeffs, axis=0, norm="ortho"), True
        shape = (*lead, self.action_dim) if self.time_steps == 1 else (*lead, self.time_steps, self.action_dim)
        return torch.from_numpy(out.astype(np.float32)).reshape(shape), torch.from_numpy(ok).reshape(lead)

    def state_dict(self) -> dict:
        """JSON-serialisable state (fits in a ``weights_only`` checkpoint)."""
        return {"format": FORMAT, "format_version": FORMAT_VERSION, "time_steps": self.time_steps,
                "action_dim": self.action_dim, "scale": self.scale, "min_token": self.min_token,
                "max_tokens": self.max_tokens, "vocab_size": self.vocab_size, "bpe": self._bpe.to_str()}

    @classmethod
    def from_state_dict(cls, state: dict, *, source: str = "state dict") -> "PretrainedFASTTokenizer":
        if not isinstance(state, dict) or state.get("format") != FORMAT or state.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{source} is not a saved PretrainedFASTTokenizer of format version {FORMAT_VERSION}")
        try:
            tok = cls(bpe=Tokenizer.from_str(state["bpe"]), time_steps=state["time_steps"],
                      action_dim=state["action_dim"], scale=state["scale"], min_token=state["min_token"],
                      max_tokens=state["max_tokens"])
        except Exception as err:  # tokenizers raises its own exception types
            raise ValueError(f"{source}: corrupted PretrainedFASTTokenizer state ({err})") from err
        if tok.vocab_size != state["vocab_size"]:
            raise ValueError(f"{source}: vocab_size {tok.vocab_size}, the state says {state['vocab_size']}")
        return tok

    def save(self, directory: str | os.PathLike) -> Path:
        """Write the processor layout it loads from (``time_horizon`` and ``action_dim`` filled in)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self._bpe.save(str(directory / TOKENIZER_FILE))
        config = {"processor_class": "UniversalActionProcessor", "scale": self.scale, "min_token": self.min_token,
                  "vocab_size": self.vocab_size, "time_horizon": self.time_steps, "action_dim": self.action_dim,
                  "max_tokens": self.max_tokens}
        tmp = directory / f".{PROCESSOR_CONFIG}.tmp"
        tmp.write_text(json.dumps(config, indent=1))
        os.replace(tmp, directory / PROCESSOR_CONFIG)  # last: a directory cut mid-save lacks it
        return directory

    def __repr__(self) -> str:
        return (f"PretrainedFASTTokenizer(T={self.time_steps}, D={self.action_dim}, scale={self.scale}, "
                f"min_token={self.min_token}, vocab_size={self.vocab_size}, max_tokens={self.max_tokens})")


def load_action_tokenizer(directory: str | os.PathLike) -> FASTActionTokenizer | PretrainedFASTTokenizer:
    """What :meth:`FASTActionTokenizer.save` or :meth:`PretrainedFASTTokenizer.save` wrote in ``directory``."""
    directory = Path(directory)
    if (directory / PROCESSOR_CONFIG).is_file():
        config = json.loads((directory / PROCESSOR_CONFIG).read_text())
        return PretrainedFASTTokenizer.from_pretrained(directory, time_steps=config["time_horizon"],
                                                       action_dim=config["action_dim"],
                                                       max_tokens=config["max_tokens"])
    return FASTActionTokenizer.load(directory)


def action_tokenizer_from_state(state: dict, *, source: str = "state dict"
                                ) -> FASTActionTokenizer | PretrainedFASTTokenizer:
    """The tokenizer of a ``state_dict()`` of either kind (a checkpoint's ``deployment["tokenizer"]``)."""
    if isinstance(state, dict) and state.get("format") == FORMAT:
        return PretrainedFASTTokenizer.from_state_dict(state, source=source)
    return FASTActionTokenizer.from_state_dict(state, source=source)
