"""The static-shape decode path: a preallocated KV cache, bucketed forward widths, and ``torch.compile``.

``vla0.model.decode_device.DeviceBatch`` grows its cache and its mask at every forward, so every
forward has a new shape. ``StaticBatch`` gives the decode forwards a small fixed set of shapes:

- the KV cache is transformers' ``StaticCache`` (``[B, heads, L, head_dim]`` per layer, ``L`` the
  prompt plus twice the token budget, rounded up to ``LENGTH_STEP``), kept per model and reused
  (``reset``) by every call with the same batch size and length, so its addresses stay put;
- a forward feeds ``width(n)`` slots, the next power of two of the ``n`` tokens the longest row
  feeds, at most the token budget: one token (greedy) and a few verify widths (speculative);
  the extra slots are masked padding, cropped after the forward like a rejected draft;
- the 2-D attention mask goes in padded to ``L`` (transformers turns it into a ``[B, 1, k, L]``
  mask outside the model's forward), and rows that finish stay in the batch, fed masked padding,
  so the batch size never changes within a call.

The cache slot of a token is its index in the cache, not its rotary position: transformers' mask
takes the query offset from the cache (``get_query_offset``, a tensor for the static layers), and
the positions (Qwen2.5-VL's ``[4, B, k]``) are passed explicitly as in the dynamic path.
Rolling back a rejected draft subtracts from each layer's ``cumulative_length`` on the device;
the slots past it are overwritten by the next forward and masked by causality until then.

With ``compile``, the decode forwards (the body of the model) run through ``torch.compile`` with
``dynamic=False``: ``mode="reduce-overhead"`` on CUDA (CUDA graphs, replayed at each width), the
default mode on the CPU. The prefill stays eager: it runs the vision tower and the model's own
position code (host syncs, one shape per prompt length), once per chunk, as ``generate`` does.

This module knows caches, shapes and compilation; which tokens to feed is ``vla0.model.decode``'s.
"""

from __future__ import annotations

import weakref

import torch
import torch.nn.functional as F
from transformers import StaticCache

from vla0.errors import UserError
from vla0.model.decode_device import ActionHead, DeviceBatch

LENGTH_STEP = 128  # the cache length is rounded up to this: prompts of similar lengths share shapes
RECOMPILE_LIMIT = 64  # graphs per compiled forward: widths x batch sizes x cache lengths of one run

_caches: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # core -> {(B, L, dtype, device): cache}
_compiled: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # module -> its compiled forward


def widths(budget: int) -> list[int]:
    """The forward widths of a call whose rows feed at most ``budget`` tokens: the powers of two
    below it, then ``budget`` itself."""
    out, w = [], 1
    while w < budget:
        out.append(w)
        w *= 2
    return [*out, budget]


def cache_length(prompt: int, budget: int) -> int:
    """Slots the cache needs: the prompt, the tokens kept (< ``budget``) and the widest forward
    (<= ``budget``) on top of them; rounded up so that a run has few lengths."""
    need = prompt + 2 * budget
    return -(-need // LENGTH_STEP) * LENGTH_STEP


class CroppableStaticCache(StaticCache):
    """``StaticCache`` whose ``crop`` rolls back on the device: the slots past the new length are
    overwritten by the next forward."""

    def crop(self, tokens_to_remove: int) -> None:  # DynamicCache's convention: a negative count
        for layer in self.layers:
            layer.cumulative_length.sub_(abs(tokens_to_remove))


def _static_cache(core, batch: int, length: int) -> CroppableStaticCache:
    """The model's cache for this shape (one per model: a new shape replaces the old one), reset."""
    config = core.config.get_text_config(decoder=True)
    kinds = set(getattr(config, "layer_types", None) or ["full_attention"])
    if kinds != {"full_attention"}:
        raise UserError(f"the static decode path needs full attention in every layer; this model has {sorted(kinds)}")
    dtype, device = next(core.parameters()).dtype, next(core.parameters()).device
    shelf = _caches.setdefault(core, {})
    key = (batch, length, dtype, device)
    if key not in shelf:
        shelf.clear()
        shelf[key] = CroppableStaticCache(config=config, max_cache_len=length)
    cache = shelf[key]
    cache.reset()
    return cache


def compiled(module: torch.nn.Module):
    """``module``'s forward through ``torch.compile``, once per module: CUDA graphs on CUDA."""
    if module not in _compiled:
        cuda = next(module.parameters()).device.type == "cuda"
        _compiled[module] = torch.compile(module, mode="reduce-overhead" if cuda else None, dynamic=False)
    return _compiled[module]


class StaticHead(ActionHead):
    """``ActionHead`` whose decode forwards run compiled (the prefill runs eager)."""

    def __init__(self, vlm, ids: torch.Tensor, compile: bool):
        super().__init__(vlm, ids)
        self.eager = True
        self.compile = compile

    def __call__(self, inputs: dict, k: int) -> torch.Tensor:  # [A, k, V] float32
        if self.eager or not self.compile:
            return super().__call__(inputs, k)
        with torch._dynamo.config.patch(recompile_limit=RECOMPILE_LIMIT):
            if self.body is None:
                logits = compiled(self.core)(**inputs, return_dict=True).logits[:, -k:]
                return logits[..., self.ids].float()
            hidden = compiled(self.body)(**inputs, return_dict=True).last_hidden_state[:, -k:]
        if torch.cuda.is_available() and hidden.is_cuda:
            hidden = hidden.clone()  # a CUDA graph's output is overwritten by its next replay
        return F.linear(hidden, self.weight, self.bias).float()


class StaticBatch(DeviceBatch):
    """``DeviceBatch`` over a preallocated cache with bucketed widths (see the module's docstring).
    ``budget``: the most tokens a row generates (``max_new``)."""

    drops_rows = False  # the batch size stays fixed: finished rows are fed masked padding

    def __init__(self, vlm, batch: dict, ids: list[int], table, penalty: float, *, budget: int, compile: bool):
        super().__init__(vlm, batch, ids, True, table, penalty)
        self.head = StaticHead(vlm, self.head.ids, compile)
        self.budget = budget
        self.length = cache_length(self.ids.shape[1], budget)
        self.cache = _static_cache(self.core, self.ids.shape[0], self.length)

    def width(self, n: int) -> int:
        return next(w for w in widths(self.budget) if w >= n)

    def prefill(self, state: int):
        self.head.eager = True
        try:
            return super().prefill(state)
        finally:
            self.head.eager = False

    def _inputs(self, k: int | None) -> dict:
        if k is None:
            return super()._inputs(None)
        # contiguous: a slice of the growing tensors has a new stride at every forward (a recompile)
        mask = F.pad(self.attn, (0, self.length - self.attn.shape[1]))  # [B, L]: one shape for every forward
        extras = {n: v[:, -k:].contiguous() for n, v in self.token_extras.items()}
        return self.core.prepare_inputs_for_generation(
            self.ids[:, -k:].contiguous(),
            past_key_values=self.cache,
            attention_mask=mask,
            position_ids=self.pos[..., -k:].contiguous(),
            use_cache=True,
            is_first_iteration=False,
            **extras,
        )
