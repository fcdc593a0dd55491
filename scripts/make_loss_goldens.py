#!/usr/bin/env python3
"""Golden values of the selector loss (paper Algorithm 3, DESIGN §6) for
crates/train/tests/loss.rs.

The reference follows Algorithm 3 literally — a loop over samples and over the
pair set P_b = {i < j : v_i v_j = 1, rho_i != rho_j} — in float64 with torch
autograd, with the logsumexp over valid prefixes as DESIGN states. The Rust loss
is dense and masked; agreeing with this loop is the check. One row holds scores
of magnitude 100 to show the log-sigmoid form does not overflow.

Writes crates/train/tests/goldens/loss.safetensors: inputs (scores f32 [B, H+1],
rho i64, valid u8, y_stop, w_rank, w_stop f32 [B]) and outputs (total, rank, stop
at lambda_stop = 1, total_half at lambda_stop = 0.5, grad = dL/dscores at 1).

Regenerate: bash scripts/setup-torch.sh && .venv-torch/bin/python scripts/make_loss_goldens.py
"""

from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "crates" / "train" / "tests" / "goldens" / "loss.safetensors"
B, H = 6, 8


def bce(x, y):
    return -(y * F.logsigmoid(x) + (1 - y) * F.logsigmoid(-x))


def algorithm_3(s, rho, valid, y_stop, w_rank, w_stop, lam):
    r = z_r = st = z_s = torch.zeros((), dtype=torch.float64)
    for b in range(s.shape[0]):
        for i in range(H + 1):
            for j in range(i + 1, H + 1):
                if valid[b, i] and valid[b, j] and rho[b, i] != rho[b, j]:
                    y = 1.0 if rho[b, i] > rho[b, j] else 0.0
                    r = r + w_rank[b] * bce(s[b, i] - s[b, j], torch.tensor(y, dtype=torch.float64))
                    z_r = z_r + w_rank[b]
        prefixes = s[b, 1:][valid[b, 1:]]
        u = s[b, 0] - torch.logsumexp(prefixes, 0)
        st = st + w_stop[b] * bce(u, y_stop[b])
        z_s = z_s + w_stop[b]
    rank = r / torch.clamp(z_r, min=1.0)
    stop = st / torch.clamp(z_s, min=1.0)
    return rank + lam * stop, rank, stop


def main():
    g = torch.Generator().manual_seed(3)
    scores = torch.randn(B, H + 1, generator=g) * 3
    scores[1] = torch.where(torch.rand(H + 1, generator=g) > 0.5, 100.0, -100.0)  # overflow check
    rho = torch.randint(0, 2 * H + 2, (B, H + 1), generator=g)
    rho[2] = torch.tensor([0] + [1] * H)  # an unsuccessful segment: all prefixes tie
    last_valid = torch.tensor([H, H, 3, 1, 5, H])
    valid = torch.arange(H + 1)[None, :] <= last_valid[:, None]
    y_stop = torch.tensor([1.0, 0.0, 0.0, 1.0, 0.0, 1.0])
    w_rank = torch.tensor([1.0, 1.0, 0.1, 1.0, 1.0, 1.0])
    w_stop = torch.tensor([3.0, 1.0, 1.5, 3.0, 3.0, 1.0])
    # Scores of invalid candidates are arbitrary: they must not matter.
    scores = torch.where(valid, scores, torch.full_like(scores, 7.5)).float()

    s = scores.double().requires_grad_(True)
    args = (rho, valid, y_stop.double(), w_rank.double(), w_stop.double())
    total, rank, stop = algorithm_3(s, *args, 1.0)
    total.backward()
    total_half, _, _ = algorithm_3(scores.double(), *args, 0.5)
    tensors = {
        "scores": scores, "rho": rho.long(), "valid": valid.to(torch.uint8), "y_stop": y_stop,
        "w_rank": w_rank, "w_stop": w_stop,
        "total": total.detach().float().reshape(1), "rank": rank.detach().float().reshape(1),
        "stop": stop.detach().float().reshape(1), "total_half": total_half.float().reshape(1),
        "grad": s.grad.float(),
    }
    assert all(torch.isfinite(t.float()).all() for t in tensors.values())
    OUT.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(OUT), metadata={"generator": "scripts/make_loss_goldens.py"})
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes): total {total.item():.6f} rank {rank.item():.6f} stop {stop.item():.6f}")


if __name__ == "__main__":
    main()
