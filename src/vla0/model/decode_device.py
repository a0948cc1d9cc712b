"""The device side of ``vla0.model.decode``'s loop: the KV cache and the per-slot tensors of a batch.

Each forward costs one host-to-device upload and one device-to-host read, nothing else. The
host (``vla0.model.decode``) decides every token; what it decided reaches the device packed into one
int64 tensor, copied from pinned memory with ``non_blocking`` (a CUDA device: no
synchronisation), and the greedy choices come back, with anything else the host needs, in one
``tolist`` (the one synchronisation). Positions, the attention holes of rejected drafts and the
rows that finished are applied on the device from that upload, at the start of the next forward;
the constraint's masks are rows of a table uploaded once, picked by a state id per slot; the
repetition penalty's hits arrive as one bit field per slot. ``docs/decoding.md``, "Host-device
synchronisation", has the budget.

This module knows tensors, the cache and the model's generation hooks; which tokens to feed and
what they mean is ``vla0.model.decode``'s business.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from vla0.errors import UserError
from vla0.model.families import body_and_head, unwrap


class NonFiniteLogits(UserError):
    """The model's outputs hold NaN or inf: argmax would pick a fixed token and the chunk would be
    garbage (fp16 overflowing, most often)."""

    def __init__(self, dtype: torch.dtype):
        name = str(dtype).removeprefix("torch.")
        fix = (
            "fp16 overflows in Qwen2.5-VL: load the policy in float32 or bfloat16 "
            "(Policy.from_pretrained(..., dtype=torch.float32))"
            if dtype == torch.float16
            else "the weights may hold NaN or inf: check the checkpoint"
        )
        super().__init__(f"the model's outputs are not finite (NaN or inf) decoding in {name}, so no chunk: {fix}")
        self.dtype = dtype


def upload(host: torch.Tensor | list, device: torch.device) -> torch.Tensor:
    """Host -> ``device`` without a synchronisation: from pinned memory with ``non_blocking``. The
    caching host allocator keeps a pinned block until the copy out of it has run, so the host
    tensor may be dropped at once. On the CPU this is the tensor itself."""
    pin = device.type == "cuda"
    if isinstance(host, list):
        host = torch.tensor(host, dtype=torch.long, pin_memory=pin)
    elif pin:
        host = host.pin_memory()
    return host.to(device, non_blocking=True)


def fetch(*tensors: torch.Tensor) -> list[list[int]]:
    """Device -> host in one read (the one synchronisation): each tensor flattened, as ints."""
    flat = torch.cat([t.reshape(-1).long() for t in tensors]).tolist()
    out, at = [], 0
    for t in tensors:
        out.append(flat[at : at + t.numel()])
        at += t.numel()
    return out


class ActionHead:
    """Logits of the action tokens only: the body's last hidden states times those rows of the
    output layer (the full vocabulary is 151,936 rows for Qwen; argmax only ever looks at these)."""

    def __init__(self, vlm, ids: torch.Tensor):  # ids: [V] on the inputs' device
        parts = body_and_head(vlm)
        self.core = parts[0] if parts else unwrap(vlm)
        self.ids = ids
        out = parts[2] if parts else None
        self.body = parts[1] if isinstance(out, torch.nn.Linear) else None  # its weight rows are read below
        if self.body is not None:
            rows = ids if ids.device == out.weight.device else ids.to(out.weight.device)  # a model split over devices
            self.weight = out.weight[rows]
            self.bias = out.bias[rows] if out.bias is not None else None

    def __call__(self, inputs: dict, k: int) -> torch.Tensor:  # [A, k, V] float32
        if self.body is None:
            logits = self.core(**inputs, return_dict=True).logits[:, -k:]
            if self.ids.device != logits.device:
                self.ids = self.ids.to(logits.device)
            return logits[..., self.ids].float()
        hidden = self.body(**inputs, return_dict=True).last_hidden_state[:, -k:]
        return F.linear(hidden, self.weight, self.bias).float()


def penalise(logits: torch.Tensor, hit: torch.Tensor, penalty: float) -> torch.Tensor:
    """transformers' ``RepetitionPenaltyLogitsProcessor`` on the ``hit`` entries: positive logits
    divided by the penalty, negative ones multiplied."""
    return torch.where(hit, torch.where(logits < 0, logits * penalty, logits / penalty), logits)


class DeviceBatch:
    """The batch being decoded: the cache and, per slot, ids, mask and positions. Slots a row
    rejected stay as holes (mask 0) when another row of the batch kept its slots; slots no row
    kept are cropped. Rows that finish leave the cache; without a cache (a reference mode that
    recomputes everything) they stay, fed masked padding, since their images cannot be split off.

    ``table``: the constraint's allowed tokens per state, ``[states, V]`` bool on the host (None:
    every token allowed); ``penalty``: the repetition penalty (1: none)."""

    drops_rows = True  # rows that finish leave the cache (``vla0.model.decode_static`` keeps them)

    def __init__(self, vlm, batch: dict, ids: list[int], use_cache: bool, table: torch.Tensor | None, penalty: float):
        from transformers import DynamicCache

        input_ids = batch["input_ids"]
        self.device = input_ids.device
        self.head = ActionHead(vlm, upload(ids, self.device))
        self.core = self.head.core
        self.dtype = next(self.core.parameters()).dtype  # named when the outputs are not finite
        self.table = upload(table, self.device) if table is not None else None  # [S, V]
        self.penalty = penalty
        self.bit = 1 << torch.arange(len(ids), device=self.device)  # [V]: output token i is bit i of a seen field
        self.ids = input_ids  # [B, S]
        self.given_mask = batch.get("attention_mask") is not None
        self.attn = batch["attention_mask"] if self.given_mask else torch.ones_like(input_ids)
        self.token_extras = {
            k: v for k, v in batch.items() if k not in ("input_ids", "attention_mask") and v.shape == input_ids.shape
        }
        self.vision = {
            k: v for k, v in batch.items() if k not in ("input_ids", "attention_mask") and k not in self.token_extras
        }
        kwargs = {"attention_mask": self.attn, **self.token_extras, **self.vision, "use_cache": use_cache}
        self.pos = self.core._prepare_position_ids_for_generation(input_ids, kwargs)  # [B, S] or [P, B, S]
        self.next_pos = self.pos[..., -1] + 1  # [B] or [P, B]: the position of each row's next token
        self.masked = False  # whether any slot is masked out: read with the prefill's result, then known on the host
        self.cache = DynamicCache(config=self.core.config.get_text_config(decoder=True)) if use_cache else None
        self.live = list(range(input_ids.shape[0]))  # the tensor row of each active row
        self.fed = 0
        # what the last forward settled, applied on the device by the next one (from its upload)
        self.keep = 0  # slots of the last forward that some active row kept
        self.kept: list[int] = []  # per tensor row (after ``select``): how many of them it keeps
        self.holes = False  # some row keeps fewer than ``keep``: its other slots are masked out
        self.select: list[int] | None = None  # the tensor rows that stay in the cache (some rows finished)

    def _inputs(self, k: int | None) -> dict:
        """The model inputs for the last ``k`` slots (None: the prefill), as generate builds them:
        the prefill gets the batch's own mask (the model drops it when nothing is padded), later
        forwards a mask only when some slot is masked out."""
        mask = self.attn if (self.given_mask if k is None else self.masked) else None
        if self.cache is not None and k is not None:
            extras = {n: v[:, -k:] for n, v in self.token_extras.items()}
            return self.core.prepare_inputs_for_generation(
                self.ids[:, -k:],
                past_key_values=self.cache,
                attention_mask=mask,
                position_ids=self.pos[..., -k:],
                use_cache=True,
                is_first_iteration=False,
                **extras,
            )
        return self.core.prepare_inputs_for_generation(
            self.ids,
            past_key_values=self.cache,
            attention_mask=mask,
            position_ids=self.pos,
            use_cache=self.cache is not None,
            is_first_iteration=True,
            **self.token_extras,
            **self.vision,
        )

    def prefill(self, state: int) -> tuple[list[list[int]], list[set[int]] | None]:
        """Feed the prompts -> per row, the index into the output vocabulary of the greedy choice
        under the constraint at ``state`` (a row of ``table``), and, with a repetition penalty,
        the output tokens each prompt holds (its padding not counted), read in the same fetch."""
        self.fed = 0
        logits = self.head(self._inputs(None), 1)  # [B, 1, V]
        finite = torch.isfinite(logits).all(-1).all(-1)  # [B]: read in the same fetch, no sync of its own
        seen = None
        if self.penalty != 1.0:
            seen = ((self.ids.unsqueeze(-1) == self.head.ids) & (self.attn != 0).unsqueeze(-1)).any(1)  # [B, V]
            logits = penalise(logits, seen.unsqueeze(1), self.penalty)
        if self.table is not None:
            logits = logits.masked_fill(~self.table[state], float("-inf"))
        padded = (self.attn == 0).any().view(1)
        choice, padded, finite, *found = fetch(logits.argmax(-1), padded, finite, *([seen] if seen is not None else []))
        self._check_finite(finite, range(len(choice)))
        self.masked = bool(padded[0])
        if not found:
            return [[c] for c in choice], None
        v = len(self.head.ids)
        hits = [found[0][r * v : (r + 1) * v] for r in range(len(choice))]
        return [[c] for c in choice], [{i for i, h in enumerate(row) if h} for row in hits]

    def forward(
        self, fed: list[list[int]], states: list[list[int]] | None, seen: list[list[int]] | None
    ) -> list[list[int]]:
        """Feed each active row its tokens -> per active row, the index into the output vocabulary
        of the greedy choice after each fed token: the repetition penalty on the output tokens
        set in ``seen`` (a bit field per fed token), then the constraint at ``states`` (a row of
        ``table`` per fed token)."""
        k = self.fed = self.width(max(len(f) for f in fed))
        rows = len(self.select) if self.select is not None else self.ids.shape[0]
        width = 2 + k * (2 + (states is not None) + (seen is not None))
        host = [[0] * width for _ in range(rows)]  # padding slots: id 0, masked out, any state, nothing seen
        for r, kept in enumerate(self.kept):
            host[r][1] = kept
        for i, (r, f) in enumerate(zip(self.live, fed)):
            row = host[r]
            row[2 : 2 + len(f)] = f
            row[2 + k : 2 + k + len(f)] = [1] * len(f)
            at = 2 + 2 * k
            for extra in (e for e in (states, seen) if e is not None):
                row[at : at + len(f)] = extra[i]
                at += k
        for r, s in enumerate(self.select or []):
            host[r][0] = s
        self.masked |= rows > len(fed) or any(len(f) < k for f in fed)
        packed = upload(host, self.device)  # [rows, width]: the one upload of this forward
        self._settle_on_device(packed[:, 0], packed[:, 1])
        new, new_attn = packed[:, 2 : 2 + k], packed[:, 2 + k : 2 + 2 * k]
        new_pos = self.next_pos.unsqueeze(-1) + torch.arange(k, device=self.device)
        self.ids = torch.cat([self.ids, new.to(self.ids.dtype)], dim=1)
        self.attn = torch.cat([self.attn, new_attn.to(self.attn.dtype)], dim=1)
        self.pos = torch.cat([self.pos, new_pos.to(self.pos.dtype)], dim=-1)
        self.token_extras = {n: torch.cat([v, v.new_zeros((rows, k))], dim=1) for n, v in self.token_extras.items()}
        logits = self.head(self._inputs(k), k)  # [rows, k, V]
        finite = torch.isfinite(logits).all(-1).all(-1)  # [rows]
        at = 2 + 2 * k
        if states is not None:
            allowed = self.table[packed[:, at : at + k]]  # [rows, k, V]
            at += k
        if seen is not None:
            logits = penalise(logits, (packed[:, at : at + k].unsqueeze(-1) & self.bit) != 0, self.penalty)
        if states is not None:
            logits = logits.masked_fill(~allowed, float("-inf"))
        choice, finite = fetch(logits.argmax(-1), finite)  # the one read of this forward
        self._check_finite(finite, self.live)
        return [choice[r * k : (r + 1) * k] for r in self.live]

    def width(self, n: int) -> int:
        """Slots a forward feeds when the longest row feeds ``n`` tokens (the rest: masked padding)."""
        return n

    def _check_finite(self, finite: list[int], rows) -> None:
        """Refuse outputs that are NaN or inf on an active row (padding rows never count)."""
        if not all(finite[r] for r in rows):
            raise NonFiniteLogits(self.dtype)

    def _settle_on_device(self, select: torch.Tensor, kept: torch.Tensor) -> None:
        """What ``settle`` left for the device: the rows that stay, the holes, the positions."""
        if self.select is not None:
            self.cache.batch_select_indices(select)
            self.ids, self.attn = self.ids.index_select(0, select), self.attn.index_select(0, select)
            self.pos, self.next_pos = self.pos.index_select(-2, select), self.next_pos.index_select(-1, select)
            self.token_extras = {n: v.index_select(0, select) for n, v in self.token_extras.items()}
            self.select = None
        if self.holes:  # in place: ``attn`` is a tensor of this loop's own by now (a cat or an index_select)
            self.attn[:, -self.keep :] *= torch.arange(self.keep, device=self.device) < kept.unsqueeze(-1)
            self.holes = False
        self.next_pos = self.next_pos + kept

    def settle(self, valid: list[int], finished: list[bool]) -> None:
        """Active row i keeps ``valid[i]`` of the slots just fed; rows that finished leave. The
        slots no row kept are cropped now (the cache's crop takes a length); the rest waits for
        the next forward's upload. After the prefill no slot was fed: the prompt stays whole."""
        if not self.fed:
            valid = [0] * len(valid)
        live = [r for r, f in zip(self.live, finished) if not f]
        if not live:  # nothing follows
            self.live = live
            return
        keep = max(v for v, f in zip(valid, finished) if not f)
        cut = self.fed - keep
        if cut:
            if self.cache is not None:
                self.cache.crop(-cut)
            self.ids, self.attn, self.pos = self.ids[:, :-cut], self.attn[:, :-cut], self.pos[..., :-cut]
            self.token_extras = {n: v[:, :-cut] for n, v in self.token_extras.items()}
        kept = dict(zip(self.live, valid))
        self.keep = keep
        self.holes = keep > 0 and any(v < keep for v in valid)
        self.masked |= self.holes
        if self.cache is not None and self.drops_rows and len(live) < len(self.live):
            self.select, self.live = live, list(range(len(live)))
            self.kept = [kept[r] for r in live]
        else:
            self.live = live
            self.kept = [kept.get(r, 0) for r in range(self.ids.shape[0])]
