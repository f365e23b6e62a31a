"""TensorDictModule that tokenizes aggregated history actions with FAST.

Tokenization runs on the CPU in NumPy and the tokenizers library; its output
ids are integers, so nothing upstream of it receives gradients. In training
the ids are usually precomputed with the dataset; inside a policy this module
tokenizes the live history.
"""
from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from aed_rl.keys import AGGREGATED_ACTION_KEY, TOKEN_IDS_KEY, TOKEN_MASK_KEY
from aed_rl.modules.fast_tokenizer import FASTActionTokenizer
from aed_rl.modules.pretrained_fast_tokenizer import PretrainedFASTTokenizer

__all__ = ["ActionTokenizerModule"]


class ActionTokenizerModule(TensorDictModuleBase):
    """``[..., V, d_f]`` endpoints (or ``[..., V, k, d_f]`` chunks) -> ids and mask ``[..., V, M]``.

    Args:
        tokenizer: a fitted :class:`FASTActionTokenizer` or a
            :class:`~aed_rl.modules.PretrainedFASTTokenizer`.

    Keyword Args:
        in_key: defaults to ``AGGREGATED_ACTION_KEY``.
        out_keys: ``(ids_key, mask_key)``; defaults to
            ``(TOKEN_IDS_KEY, TOKEN_MASK_KEY)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> tok = FASTActionTokenizer.fit(torch.rand(500, 4) * 2 - 1, vocab_size=64, max_tokens=6)
        >>> module = ActionTokenizerModule(tok)
        >>> td = TensorDict({("aed", "aggregated_action"): torch.rand(3, 8, 4)}, batch_size=[3])
        >>> module(td)["aed", "token_ids"].shape
        torch.Size([3, 8, 6])
    """

    def __init__(
        self,
        tokenizer: FASTActionTokenizer | PretrainedFASTTokenizer,
        *,
        in_key: NestedKey = AGGREGATED_ACTION_KEY,
        out_keys: tuple[NestedKey, NestedKey] = (TOKEN_IDS_KEY, TOKEN_MASK_KEY),
    ) -> None:
        super().__init__()
        if not isinstance(tokenizer, (FASTActionTokenizer, PretrainedFASTTokenizer)):
            raise TypeError(f"tokenizer must be a FASTActionTokenizer or a PretrainedFASTTokenizer, got "
                            f"{type(tokenizer).__name__}")
        self.tokenizer = tokenizer
        self.in_keys = [in_key]
        self.out_keys = list(out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get(self.in_keys[0], None)
        if actions is None:
            raise KeyError(f"ActionTokenizerModule: missing key {self.in_keys[0]!r} (aggregated actions)")
        ids, mask = self.tokenizer.encode(actions)
        tensordict.set(self.out_keys[0], ids.to(actions.device))
        tensordict.set(self.out_keys[1], mask.to(actions.device))
        return tensordict
