#!/usr/bin/env python3
"""PyTorch eager reference for `sparkvla bench selector`: the whole selector training step.

The same graph as `crates/model/src/selector.rs` and the modules it calls: the frozen SigLIP
tower (pre-LN layers, tanh GELU, LayerNorm eps 1e-6), anchor-guided pruning (learned queries
plus the projected anchor, cross-attention over each camera's tokens, MLP_coord, a sigmoid,
bilinear `grid_sample` with `align_corners=True` and border padding, W_v), the shallow Gemma
pass (embedding × √d, (1 + w) RMSNorm, rotate-half RoPE from position 0, one key/value head
shared by the query heads, GeGLU with tanh GELU, LoRA on every projection merged as
`W + α/r · A B`, a bidirectional mask over the real tokens, read at the last command token),
the anchor (MLP_anchor over the pool, then the current anchor attending to the pool's valid
entries) and the scorer (LayerNorm eps 1e-5, invalid keys hidden, actions past the end
zeroed). The selector's own heads use the exact (erf) GELU. What is frozen in the bench is
frozen here (`requires_grad` False, left out of AdamW): the embedding, the final norm and
every base tensor of the context layers, their norms included, and the vision tower unless
`--vision trained` (the mini preset's `train.selector.vision`). A step is forward, the
stop-aware loss of Algorithm 3 (`crates/train/src/loss.rs`, λ_stop = 1) on the batch's
targets, backward and AdamW (lr 1e-4, eps 1e-8, weight decay 0.01). With `--parts N` the
loss is that of burn's micro-batch parts: the batch's rows split into N contiguous runs, each
run's loss weighted by its share of the rows (the forward pass still takes the whole batch).

Prints one JSON line last: samples_per_s, step_s, params (all, frozen included), trainable,
torch version, threads, and with --inputs the loss of the first step before any update.

Parity (`--weights W --inputs I`, both safetensors):

  W holds every tensor of the selector under burn's module paths, in burn's layout, as
  `sparkvla_model::weights::save_module` writes it: `vision.…`, `anchor.…`, `pruning.…`,
  `context.backbone.{embed_tokens.weight, layers.N.…, norm.weight}`, `context.state_mlp.…`,
  `scorer.…`. Linear weights are `[d_in, d_out]` (transposed here), LayerNorm parameters are
  `gamma` / `beta`, a LoRA adapter on `X.weight` is `X.weight.lora.a` `[d_in, r]` and
  `X.weight.lora.b` `[r, d_out]` beside its base `X.weight`. Every tensor of the model must be
  there and nothing else.

  I holds the batch: `images` f32 [b, cameras, 3, S, S] in [-1, 1], `state` f32 [b, d_s],
  `command_ids` i64 [b, L] right-padded, `command_lengths` i64 [b], `actions` f32 [b, H, d_a],
  `valid` bool [b, H + 1], `pool` f32 [b, k, d] (planner states the anchor is pooled from),
  `pool_lengths` i64 [b], and the loss's targets: `rho` i64 [b, H + 1], `y_stop`, `w_rank`
  and `w_stop` f32 [b].

`--bundle POLICY` instead reads a policy bundle with trainable selector weights as the Rust
side builds it (the planner's tower and first context layers, the selector's own tensors on
top), so the name mapping can be checked against a trained run without the Rust side.

By hand:
    .venv-torch/bin/python scripts/bench_selector_reference.py --threads 1 --steps 3
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn


def blocked_keys(valid, queries):
    """`[b, keys]` validity → `[b, 1, queries, keys]`, true where a key is hidden."""
    b, keys = valid.shape
    return (~valid)[:, None, None, :].expand(b, 1, queries, keys)


def attend(q, k, v, blocked, scale):
    heads = q.shape[1]
    if k.shape[1] != heads:
        # Each key/value head serves a contiguous group of query heads.
        b, kv, s, hd = k.shape
        k = k[:, :, None].expand(b, kv, heads // kv, s, hd).reshape(b, heads, s, hd)
        v = v[:, :, None].expand(b, kv, heads // kv, s, hd).reshape(b, heads, s, hd)
    mask = None if blocked is None else ~blocked
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=scale)


def split_heads(x, heads):
    b, s, w = x.shape
    return x.view(b, s, heads, w // heads).transpose(1, 2)


def merge_heads(x):
    b, h, s, hd = x.shape
    return x.transpose(1, 2).reshape(b, s, h * hd)


class GeluMlp(nn.Module):
    def __init__(self, d_in, d_hidden, d_out, tanh=False):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(d_in, d_hidden), nn.Linear(d_hidden, d_out)
        self.approximate = "tanh" if tanh else "none"

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate=self.approximate))


class LoraLinear(nn.Module):
    """A bias-free projection with a frozen base and a trainable rank-r adapter."""

    def __init__(self, d_in, d_out, rank, alpha):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(d_out, d_in), requires_grad=False)
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        # The factors keep burn's orientation, so they load without a transpose.
        self.lora_a = nn.Parameter(torch.randn(d_in, rank) / rank)
        self.lora_b = nn.Parameter(torch.zeros(rank, d_out))
        self.scale = alpha / rank

    def forward(self, x):
        # Merged before the product, as burn composes an adapted weight.
        return F.linear(x, self.weight + (self.lora_a @ self.lora_b * self.scale).t())


class GemmaRmsNorm(nn.Module):
    def __init__(self, d, eps):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(d))
        self.eps = eps

    def forward(self, x):
        return x * (x.square().mean(-1, keepdim=True) + self.eps).sqrt().reciprocal() * (1.0 + self.weight)


class VisionAttention(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.q_proj, self.k_proj, self.v_proj, self.out_proj = (nn.Linear(d, d) for _ in range(4))
        self.heads = heads

    def forward(self, x):
        q, k, v = (split_heads(p(x), self.heads) for p in (self.q_proj, self.k_proj, self.v_proj))
        return self.out_proj(merge_heads(attend(q, k, v, None, (x.shape[-1] // self.heads) ** -0.5)))


class EncoderLayer(nn.Module):
    def __init__(self, a):
        super().__init__()
        d = a.vision_width
        self.layer_norm1 = nn.LayerNorm(d, eps=a.vision_eps)
        self.self_attn = VisionAttention(d, a.vision_heads)
        self.layer_norm2 = nn.LayerNorm(d, eps=a.vision_eps)
        self.mlp = GeluMlp(d, a.vision_ff, d, tanh=True)

    def forward(self, x):
        x = x + self.self_attn(self.layer_norm1(x))
        return x + self.mlp(self.layer_norm2(x))


class Vision(nn.Module):
    def __init__(self, a):
        super().__init__()
        d, g = a.vision_width, a.image_size // a.patch_size
        self.embeddings = nn.Module()
        self.embeddings.patch_embedding = nn.Conv2d(3, d, a.patch_size, stride=a.patch_size)
        self.embeddings.position_embedding = nn.Embedding(g * g, d)
        self.encoder = nn.Module()
        self.encoder.layers = nn.ModuleList(EncoderLayer(a) for _ in range(a.vision_layers))
        self.post_layernorm = nn.LayerNorm(d, eps=a.vision_eps)

    def forward(self, pixels):
        """`[b, c, 3, S, S]` → `[b, c, n, d_v]`."""
        b, c = pixels.shape[:2]
        patches = self.embeddings.patch_embedding(pixels.flatten(0, 1))
        x = patches.flatten(2).transpose(1, 2) + self.embeddings.position_embedding.weight
        for layer in self.encoder.layers:
            x = layer(x)
        x = self.post_layernorm(x)
        return x.view(b, c, *x.shape[1:])


class Anchor(nn.Module):
    def __init__(self, a):
        super().__init__()
        d = a.width
        self.mlp = GeluMlp(d, a.anchor_hidden, d)
        self.q_proj, self.k_proj, self.v_proj, self.out_proj = (nn.Linear(d, d) for _ in range(4))
        self.heads = a.anchor_heads

    def forward(self, planner_states, lengths):
        pool = self.mlp(planner_states)
        b, k, d = pool.shape
        valid = torch.arange(k)[None, :] < lengths[:, None]
        current = pool[torch.arange(b), lengths - 1][:, None]
        q = split_heads(self.q_proj(current), self.heads)
        keys, values = split_heads(self.k_proj(pool), self.heads), split_heads(self.v_proj(pool), self.heads)
        attended = attend(q, keys, values, blocked_keys(valid, 1), (d // self.heads) ** -0.5)
        return self.out_proj(merge_heads(attended)).view(b, d)


class Pruning(nn.Module):
    def __init__(self, a):
        super().__init__()
        w, d_v = a.coord_width, a.vision_width
        self.queries = nn.Parameter(torch.randn(a.queries, w) * 0.02)
        self.anchor_proj = nn.Linear(a.width, w)
        self.q_proj, self.out_proj = nn.Linear(w, w), nn.Linear(w, w)
        self.k_proj, self.v_proj = nn.Linear(d_v, w), nn.Linear(d_v, w)
        self.coord_mlp = GeluMlp(a.queries * w, w, 2 * a.tokens)
        self.w_v = nn.Linear(d_v, a.width)
        self.heads, self.grid = a.coord_heads, a.image_size // a.patch_size

    def forward(self, anchor, visual):
        b, c, n, d_v = visual.shape
        q, w = self.queries.shape
        conditioned = self.queries + self.anchor_proj(anchor)[:, None]
        conditioned = conditioned[:, None].expand(b, c, q, w).reshape(b * c, q, w)
        visual = visual.reshape(b * c, n, d_v)
        summary = attend(
            split_heads(self.q_proj(conditioned), self.heads),
            split_heads(self.k_proj(visual), self.heads),
            split_heads(self.v_proj(visual), self.heads),
            None,
            (w // self.heads) ** -0.5,
        )
        raw = self.coord_mlp(self.out_proj(merge_heads(summary)).reshape(b * c, q * w))
        coordinates = torch.sigmoid(raw).view(b, c, raw.shape[1] // 2, 2)
        sampled = self.sample(visual.view(b, c, n, d_v), coordinates)
        return self.w_v(sampled.flatten(1, 2))

    def sample(self, visual, coordinates):
        """Bilinear samples `[b, c, K, d_v]` of each camera's token grid at `[b, c, K, 2]` points.

        (x, y) = (column, row) in [0, 1], 0 and 1 at the centres of the outer cells.
        """
        b, c, n, d_v = visual.shape
        kept = coordinates.shape[2]
        grid = visual.reshape(b * c, n, d_v).transpose(1, 2).reshape(b * c, d_v, self.grid, self.grid)
        points = coordinates.reshape(b * c, 1, kept, 2) * 2.0 - 1.0
        sampled = F.grid_sample(grid, points, mode="bilinear", padding_mode="border", align_corners=True)
        return sampled.view(b * c, d_v, kept).transpose(1, 2).reshape(b, c, kept, d_v)


class DecoderLayer(nn.Module):
    def __init__(self, a):
        super().__init__()
        d, hd, r, alpha = a.width, a.head_dim, a.lora_rank, a.lora_alpha
        self.input_layernorm = GemmaRmsNorm(d, a.rms_eps)
        self.self_attn = nn.Module()
        self.self_attn.q_proj = LoraLinear(d, a.heads * hd, r, alpha)
        self.self_attn.k_proj = LoraLinear(d, a.kv_heads * hd, r, alpha)
        self.self_attn.v_proj = LoraLinear(d, a.kv_heads * hd, r, alpha)
        self.self_attn.o_proj = LoraLinear(a.heads * hd, d, r, alpha)
        self.post_attention_layernorm = GemmaRmsNorm(d, a.rms_eps)
        self.mlp = nn.Module()
        self.mlp.gate_proj = LoraLinear(d, a.ff, r, alpha)
        self.mlp.up_proj = LoraLinear(d, a.ff, r, alpha)
        self.mlp.down_proj = LoraLinear(a.ff, d, r, alpha)
        self.heads, self.kv_heads, self.head_dim = a.heads, a.kv_heads, a.head_dim

    def forward(self, x, cos, sin, blocked):
        def rope(t):
            first, second = t.chunk(2, dim=-1)
            return t * cos + torch.cat([-second, first], -1) * sin

        h = self.input_layernorm(x)
        attn = self.self_attn
        q = rope(split_heads(attn.q_proj(h), self.heads))
        k = rope(split_heads(attn.k_proj(h), self.kv_heads))
        v = split_heads(attn.v_proj(h), self.kv_heads)
        x = x + attn.o_proj(merge_heads(attend(q, k, v, blocked, self.head_dim**-0.5)))
        h = self.post_attention_layernorm(x)
        mlp = self.mlp
        return x + mlp.down_proj(F.gelu(mlp.gate_proj(h), approximate="tanh") * mlp.up_proj(h))


class Context(nn.Module):
    def __init__(self, a):
        super().__init__()
        self.backbone = nn.Module()
        self.backbone.embed_tokens = nn.Embedding(a.vocab, a.width)
        nn.init.normal_(self.backbone.embed_tokens.weight, std=0.02)
        self.backbone.layers = nn.ModuleList(DecoderLayer(a) for _ in range(a.context_layers))
        # Carried, as in burn, but never applied: m_t is read before the final norm.
        self.backbone.norm = GemmaRmsNorm(a.width, a.rms_eps)
        self.state_mlp = GeluMlp(a.state_dim, a.width, a.width)
        self.head_dim, self.theta = a.head_dim, a.rope_theta

    def forward(self, visual, state, ids, lengths):
        b, visual_tokens, d = visual.shape
        command = self.backbone.embed_tokens(ids) * torch.tensor(math.sqrt(d), dtype=torch.float32)
        x = torch.cat([visual, self.state_mlp(state)[:, None], command], 1)
        seq = x.shape[1]
        real = visual_tokens + 1 + lengths
        i, j = torch.arange(seq)[:, None], torch.arange(seq)[None, :]
        # Real tokens see every real token; padding queries attend causally so no row is empty.
        visible = torch.where(i < real[:, None, None], j < real[:, None, None], j <= i)
        blocked = (~visible)[:, None]
        cos, sin = self.rope_tables(seq)
        for layer in self.backbone.layers:
            x = layer(x, cos, sin, blocked)
        return x[torch.arange(b), real - 1]

    def rope_tables(self, seq):
        """Cosines and sines `[seq, head_dim]` for positions `0..seq`."""
        half = self.head_dim // 2
        # Frequencies in f64 and rounded once, angles in f32, as the Rust tables are built.
        inverse = torch.tensor([1.0 / self.theta ** (2.0 * k / self.head_dim) for k in range(half)],
                               dtype=torch.float64).float()
        angles = torch.arange(seq, dtype=torch.float32)[:, None] * inverse
        angles = torch.cat([angles, angles], -1)
        return angles.cos(), angles.sin()


class ScorerLayer(nn.Module):
    def __init__(self, a):
        super().__init__()
        d = a.scorer_width
        self.norm1 = nn.LayerNorm(d, eps=a.scorer_eps)
        self.q_proj, self.k_proj, self.v_proj, self.out_proj = (nn.Linear(d, d) for _ in range(4))
        self.norm2 = nn.LayerNorm(d, eps=a.scorer_eps)
        self.mlp = GeluMlp(d, a.scorer_ff, d)
        self.heads = a.scorer_heads

    def forward(self, x, blocked):
        h = self.norm1(x)
        q, k, v = (split_heads(p(h), self.heads) for p in (self.q_proj, self.k_proj, self.v_proj))
        x = x + self.out_proj(merge_heads(attend(q, k, v, blocked, (x.shape[-1] // self.heads) ** -0.5)))
        return x + self.mlp(self.norm2(x))


class Scorer(nn.Module):
    def __init__(self, a):
        super().__init__()
        d, d_r = a.width, a.scorer_width
        self.anchor_norm, self.hidden_norm = nn.LayerNorm(d, eps=a.scorer_eps), nn.LayerNorm(d, eps=a.scorer_eps)
        self.anchor_proj, self.hidden_proj = nn.Linear(d, d_r), nn.Linear(d, d_r)
        self.stop_embedding = nn.Parameter(torch.randn(d_r) * 0.02)
        self.action_mlp = GeluMlp(a.action_dim, d_r, d_r)
        self.length_embedding = nn.Parameter(torch.randn(a.horizon, d_r) * 0.02)
        self.layers = nn.ModuleList(ScorerLayer(a) for _ in range(a.scorer_layers))
        self.final_norm = nn.LayerNorm(d_r, eps=a.scorer_eps)
        self.score_mlp = GeluMlp(d_r, d_r, 1)

    def forward(self, anchor, hidden, actions, valid):
        b, horizon, _ = actions.shape
        # Zeroed past the episode end: a hidden key's value still enters the weighted sum.
        actions = actions.masked_fill(~valid[:, 1:, None], 0.0)
        x = torch.cat(
            [
                self.anchor_proj(self.anchor_norm(anchor))[:, None],
                self.hidden_proj(self.hidden_norm(hidden))[:, None],
                self.stop_embedding.expand(b, 1, -1),
                self.action_mlp(actions) + self.length_embedding,
            ],
            1,
        )
        keys = torch.cat([torch.ones(b, 2, dtype=torch.bool), valid], 1)
        blocked = blocked_keys(keys, x.shape[1])
        for layer in self.layers:
            x = layer(x, blocked)
        return self.score_mlp(self.final_norm(x[:, 2:])).view(b, horizon + 1)


class Selector(nn.Module):
    def __init__(self, a):
        super().__init__()
        self.vision, self.anchor, self.pruning = Vision(a), Anchor(a), Pruning(a)
        self.context, self.scorer = Context(a), Scorer(a)
        frozen_parts = (self.context.backbone,) if a.vision == "trained" else (self.vision, self.context.backbone)
        for frozen in frozen_parts:
            for name, p in frozen.named_parameters():
                if not name.endswith(("lora_a", "lora_b")):
                    p.requires_grad_(False)

    def forward(self, batch):
        anchor = self.anchor(batch["pool"], batch["pool_lengths"])
        visual = self.vision(batch["images"])
        tokens = self.pruning(anchor, visual)
        hidden = self.context(tokens, batch["state"], batch["command_ids"], batch["command_lengths"])
        return self.scorer(anchor, hidden, batch["actions"], batch["valid"])


# burn's LayerNorm calls its scale and shift `gamma` and `beta`.
LAYER_NORM_NAMES = {"weight": "gamma", "bias": "beta"}


def burn_layout(model):
    """Each parameter's burn module path, and how a burn tensor becomes it."""
    layout = {}
    for name, param in model.named_parameters():
        owner_name, _, field = name.rpartition(".")
        owner = model.get_submodule(owner_name)
        burn, transpose = name, False
        if isinstance(owner, nn.LayerNorm):
            burn = f"{owner_name}.{LAYER_NORM_NAMES[field]}"
        elif isinstance(owner, LoraLinear) and field in ("lora_a", "lora_b"):
            burn = f"{owner_name}.weight.lora.{field[-1]}"
        elif isinstance(owner, (nn.Linear, LoraLinear)) and field == "weight":
            transpose = True
        layout[name] = (burn, transpose, param)
    return layout


def load_burn_tensors(model, tensors, source):
    """Copies burn-layout tensors into the model; every parameter must be filled and every tensor used."""
    layout = burn_layout(model)
    missing = [burn for burn, _, _ in layout.values() if burn not in tensors]
    used = {burn for burn, _, _ in layout.values()}
    unexpected = sorted(set(tensors) - used)
    wrong = []
    with torch.no_grad():
        for burn, transpose, param in layout.values():
            if burn not in tensors:
                continue
            value = tensors[burn].float()
            value = value.t() if transpose else value
            if tuple(value.shape) != tuple(param.shape):
                wrong.append(f"{burn}: {list(tensors[burn].shape)} in the file, the model needs "
                             f"{list(param.shape[::-1] if transpose else param.shape)}")
                continue
            param.copy_(value)
    problems = [f"missing {name}" for name in missing] + [f"unexpected {name}" for name in unexpected] + wrong
    if problems:
        shown = "; ".join(problems[:8])
        raise SystemExit(f"{source}: {len(problems)} tensor(s) do not fit the model: {shown}")
    values = sum(param.numel() for _, _, param in layout.values())
    print(f"{source}: all {len(layout)} tensors ({values} values) found and fitted", file=sys.stderr)
    return len(layout)


def bundle_tensors(bundle, context_layers):
    """A trainable-weights policy bundle's tensors as the whole selector's burn paths."""
    from safetensors.torch import load_file

    manifest = json.loads((bundle / "policy.json").read_text())
    kind = manifest["selector_weights"]
    if kind not in ("trainable", "trainable-with-vision"):
        raise SystemExit(f"{bundle}: selector_weights = {kind}; only trainable bundles are read")
    tensors = {}
    for name, value in load_file(str(bundle / "planner.safetensors")).items():
        if name.startswith("vision_tower."):
            tensors["vision." + name[len("vision_tower."):]] = value
        elif name.startswith("language_model."):
            rest = name[len("language_model."):]
            if rest.startswith("layers.") and int(rest.split(".")[1]) >= context_layers:
                continue
            tensors["context.backbone." + rest] = value
    # The selector's own tensors go over the planner's (its vision tower, where it trained one).
    tensors.update(load_file(str(bundle / "selector.safetensors")))
    return tensors


def algorithm_3(s, rho, valid, y_stop, w_rank, w_stop, lambda_stop=1.0):
    """The stop-aware loss on scores `[b, H + 1]` (STOP first), batched as burn computes it."""
    c = s.shape[1]
    upper = torch.ones(c, c, dtype=torch.bool).triu(1)
    pairs = upper & valid[:, :, None] & valid[:, None, :] & (rho[:, :, None] != rho[:, None, :])
    y = (rho[:, :, None] > rho[:, None, :]).float()
    terms = F.binary_cross_entropy_with_logits(s[:, :, None] - s[:, None, :], y, reduction="none")
    weight = w_rank[:, None, None] * pairs
    rank = torch.where(pairs, terms, 0.0).mul(weight).sum() / weight.sum().clamp(min=1.0)
    u = s[:, 0] - torch.logsumexp(s[:, 1:].masked_fill(~valid[:, 1:], float("-inf")), 1)
    stop_terms = F.binary_cross_entropy_with_logits(u, y_stop, reduction="none")
    stop = (stop_terms * w_stop).sum() / w_stop.sum().clamp(min=1.0)
    return rank + lambda_stop * stop


def parts_loss(scores, batch, parts):
    """burn's micro-batch loss: each contiguous run of rows weighted by its share."""
    b = scores.shape[0]
    parts = max(1, min(parts, b))
    base, extra = divmod(b, parts)
    total, start = 0.0, 0
    for i in range(parts):
        rows = slice(start, start + base + (i < extra))
        start = rows.stop
        part = algorithm_3(
            scores[rows], batch["rho"][rows], batch["valid"][rows],
            batch["y_stop"][rows], batch["w_rank"][rows], batch["w_stop"][rows],
        )
        total = total + part * ((rows.stop - rows.start) / b)
    return total


def random_batch(a):
    b, h = a.batch, a.horizon
    lengths = torch.tensor([4 + i % 3 for i in range(b)])
    ids = torch.zeros(b, int(lengths.max()), dtype=torch.long)
    for i, n in enumerate(lengths.tolist()):
        ids[i, :n] = 4 + torch.arange(n)
    valid = torch.ones(b, h + 1, dtype=torch.bool)
    valid[0, h // 2 + 1:] = False  # one row runs past its episode end, as the bench's
    uniform = lambda *shape: torch.rand(*shape) * 2 - 1
    rho = torch.randint(0, 4, (b, h + 1))
    rows = torch.arange(b)
    return {
        "rho": rho,
        "y_stop": (rows % 2).float(),
        "w_rank": 1.0 + 0.5 * (rows % 3).float(),
        "w_stop": 1.0 + 2.0 * (rows % 2).float(),
        "images": uniform(b, a.cameras, 3, a.image_size, a.image_size),
        "state": uniform(b, a.state_dim),
        "command_ids": ids,
        "command_lengths": lengths,
        "actions": uniform(b, h, a.action_dim),
        "valid": valid,
        "pool": uniform(b, 3, a.width),
        "pool_lengths": torch.tensor([1 + i % 3 for i in range(b)]),
    }


def read_batch(path, a):
    from safetensors.torch import load_file

    raw = load_file(str(path))
    expected = [
        "images", "state", "command_ids", "command_lengths", "actions", "valid", "pool", "pool_lengths",
        "rho", "y_stop", "w_rank", "w_stop",
    ]
    absent = [name for name in expected if name not in raw]
    if absent:
        raise SystemExit(f"{path}: no {', '.join(absent)}")
    batch = {name: raw[name] for name in expected}
    for name in ("images", "state", "actions", "pool", "y_stop", "w_rank", "w_stop"):
        batch[name] = batch[name].float()
    for name in ("command_ids", "command_lengths", "pool_lengths", "rho"):
        batch[name] = batch[name].long()
    batch["valid"] = batch["valid"].bool()
    b = batch["images"].shape[0]
    want = {
        "images": (b, a.cameras, 3, a.image_size, a.image_size), "state": (b, a.state_dim),
        "actions": (b, a.horizon, a.action_dim), "valid": (b, a.horizon + 1),
        "command_lengths": (b,), "pool_lengths": (b,), "rho": (b, a.horizon + 1),
        "y_stop": (b,), "w_rank": (b,), "w_stop": (b,),
    }
    for name, shape in want.items():
        if tuple(batch[name].shape) != shape:
            raise SystemExit(f"{path}: {name} is {list(batch[name].shape)}, the model takes {list(shape)}")
    if batch["pool"].ndim != 3 or batch["pool"].shape[0] != b or batch["pool"].shape[2] != a.width:
        raise SystemExit(f"{path}: pool is {list(batch['pool'].shape)}, the model takes [{b}, k, {a.width}]")
    return batch


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    # Defaults: configs/mini.toml; the bench passes every value explicitly.
    for name, kind, default in [
        ("batch", int, 8), ("steps", int, 5), ("warmup", int, 1), ("threads", int, 0),
        ("cameras", int, 2), ("image-size", int, 64), ("patch-size", int, 8),
        ("vision-width", int, 64), ("vision-ff", int, 128), ("vision-layers", int, 2),
        ("vision-heads", int, 4), ("vision-eps", float, 1e-6),
        ("vocab", int, 512), ("width", int, 128), ("ff", int, 256), ("heads", int, 4),
        ("kv-heads", int, 1), ("head-dim", int, 32), ("rms-eps", float, 1e-6), ("rope-theta", float, 10000.0),
        ("context-layers", int, 2), ("state-dim", int, 8), ("lora-rank", int, 4), ("lora-alpha", float, 4.0),
        ("anchor-hidden", int, 128), ("anchor-heads", int, 4),
        ("tokens", int, 8), ("queries", int, 4), ("coord-width", int, 64), ("coord-heads", int, 4),
        ("scorer-width", int, 128), ("scorer-layers", int, 2), ("scorer-heads", int, 4), ("scorer-ff", int, 256),
        ("scorer-eps", float, 1e-5), ("horizon", int, 50), ("action-dim", int, 7),
    ]:
        p.add_argument(f"--{name}", type=kind, default=default)
    p.add_argument("--parts", type=int, default=1, help="burn's micro-batch parts the loss is split as")
    p.add_argument("--vision", choices=("frozen", "trained"), default="trained",
                   help="train.selector.vision (configs/mini.toml trains the tower)")
    p.add_argument("--weights", type=Path, help="the whole selector, burn paths and layout (see above)")
    p.add_argument("--inputs", type=Path, help="the batch (see above); reports its first-step loss")
    p.add_argument("--bundle", type=Path, help="a policy bundle with trainable selector weights")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)

    model = Selector(a)
    if a.weights and a.bundle:
        raise SystemExit("--weights and --bundle both name the weights; give one")
    if a.weights:
        from safetensors.torch import load_file

        load_burn_tensors(model, load_file(str(a.weights)), a.weights)
    elif a.bundle:
        load_burn_tensors(model, bundle_tensors(a.bundle, a.context_layers), a.bundle)
    batch = read_batch(a.inputs, a) if a.inputs else random_batch(a)
    b = batch["images"].shape[0]
    if b != a.batch:
        raise SystemExit(f"{a.inputs} holds {b} decisions, --batch says {a.batch}")

    trainable = [t for t in model.parameters() if t.requires_grad]
    optim = torch.optim.AdamW(trainable, lr=1e-4, eps=1e-8, weight_decay=0.01)

    def step():
        optim.zero_grad(set_to_none=True)
        loss = parts_loss(model(batch), batch, a.parts)
        loss.backward()
        optim.step()
        return loss.detach()

    first = None
    if a.inputs and a.warmup == 0:
        with torch.no_grad():
            first = parts_loss(model(batch), batch, a.parts)
    for i in range(a.warmup):
        loss = step()
        if i == 0:
            first = loss
    start = time.perf_counter()
    for _ in range(a.steps):
        step()
    step_s = (time.perf_counter() - start) / max(a.steps, 1)
    result = {
        "samples_per_s": b / step_s, "step_s": step_s,
        "params": sum(t.numel() for t in model.parameters()),
        "trainable": sum(t.numel() for t in trainable),
        "torch": torch.__version__, "threads": torch.get_num_threads(),
    }
    if a.inputs:
        result["loss"] = float(first)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
