#!/usr/bin/env python3
"""PyTorch eager reference for `sparkvla bench scorer`.

Builds the same scoring head as `crates/model/src/scorer.rs` — LayerNorm + linear
context tokens, a learned STOP embedding, MLP_a(action) + length embedding, pre-LN
transformer layers with full attention and an invalid-key mask, a final norm and
MLP_score, exact (erf) GELU as the selector heads use — and times forward + backward + AdamW
(eps 1e-8, weight decay 0.01) on random inputs, loss = mean(score²).

Prints one JSON line: samples_per_s, step_s, params, torch version, threads.
Run by the bench itself; by hand:
    .venv-torch/bin/python scripts/bench_reference.py --batch 16 --d-context 2048
"""

import argparse
import json
import time

import torch
import torch.nn.functional as F
from torch import nn


class Mlp(nn.Module):
    def __init__(self, d_in, d_hidden, d_out):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_out)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Layer(nn.Module):
    def __init__(self, d, heads, d_ff):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(d)
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))
        self.norm2 = nn.LayerNorm(d)
        self.mlp = Mlp(d, d_ff, d)

    def forward(self, x, blocked):
        b, s, d = x.shape
        h = self.norm1(x)
        split = lambda t: t.view(b, s, self.heads, d // self.heads).transpose(1, 2)
        attended = F.scaled_dot_product_attention(
            split(self.q(h)), split(self.k(h)), split(self.v(h)), attn_mask=~blocked
        )
        x = x + self.o(attended.transpose(1, 2).reshape(b, s, d))
        return x + self.mlp(self.norm2(x))


class Scorer(nn.Module):
    def __init__(self, d_context, action_dim, horizon, d, layers, heads, d_ff):
        super().__init__()
        self.anchor_norm, self.hidden_norm = nn.LayerNorm(d_context), nn.LayerNorm(d_context)
        self.anchor_proj, self.hidden_proj = nn.Linear(d_context, d), nn.Linear(d_context, d)
        self.stop = nn.Parameter(torch.randn(d) * 0.02)
        self.action_mlp = Mlp(action_dim, d, d)
        self.length = nn.Parameter(torch.randn(horizon, d) * 0.02)
        self.layers = nn.ModuleList(Layer(d, heads, d_ff) for _ in range(layers))
        self.final_norm = nn.LayerNorm(d)
        self.score = Mlp(d, d, 1)

    def forward(self, anchor, hidden, actions, valid):
        b, horizon, _ = actions.shape
        x = torch.cat(
            [
                self.anchor_proj(self.anchor_norm(anchor))[:, None],
                self.hidden_proj(self.hidden_norm(hidden))[:, None],
                self.stop.expand(b, 1, -1),
                self.action_mlp(actions) + self.length,
            ],
            1,
        )
        keys = torch.cat([torch.ones(b, 2, dtype=torch.bool), valid], 1)
        blocked = (~keys)[:, None, None, :].expand(b, 1, x.shape[1], x.shape[1])
        for layer in self.layers:
            x = layer(x, blocked)
        return self.score(self.final_norm(x[:, 2:])).squeeze(-1)


def main():
    p = argparse.ArgumentParser()
    for name, default in [("batch", 16), ("steps", 10), ("warmup", 2), ("d-context", 2048), ("d-model", 1024),
                          ("layers", 2), ("heads", 8), ("d-ff", 4096), ("horizon", 50), ("action-dim", 7),
                          ("threads", 0)]:
        p.add_argument(f"--{name}", type=int, default=default)
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = Scorer(a.d_context, a.action_dim, a.horizon, a.d_model, a.layers, a.heads, a.d_ff)
    optim = torch.optim.AdamW(model.parameters(), lr=1e-4, eps=1e-8, weight_decay=0.01)
    anchor, hidden = torch.randn(a.batch, a.d_context), torch.randn(a.batch, a.d_context)
    actions = torch.randn(a.batch, a.horizon, a.action_dim)
    valid = torch.ones(a.batch, a.horizon + 1, dtype=torch.bool)
    valid[0, a.horizon // 2 + 1:] = False  # one row runs past its episode end

    def step():
        optim.zero_grad(set_to_none=True)
        loss = model(anchor, hidden, actions, valid).square().mean()
        loss.backward()
        optim.step()

    for _ in range(a.warmup):
        step()
    start = time.perf_counter()
    for _ in range(a.steps):
        step()
    step_s = (time.perf_counter() - start) / a.steps
    print(json.dumps({
        "samples_per_s": a.batch / step_s, "step_s": step_s,
        "params": sum(t.numel() for t in model.parameters()),
        "torch": torch.__version__, "threads": torch.get_num_threads(),
    }))


if __name__ == "__main__":
    main()
