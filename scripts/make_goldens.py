"""Parity goldens for the Rust SigLIP / Gemma / PaliGemma modules, made with HuggingFace transformers.

Produces crates/model/tests/goldens/:
  configs.json                the three tiny configs, every semantic fact the Rust side relies on (checked
                              here against transformers 4.57.1, numerically and by reading its source), the
                              mask conventions and what every tensor in every file is
  siglip.safetensors          SiglipVisionModel state_dict (random weights)
  siglip_io.safetensors       pixel_values, hidden_states_{i}, last_hidden_state
  gemma.safetensors           GemmaForCausalLM state_dict (random weights, lm_head tied to embed_tokens)
  gemma_io.safetensors        input_ids, prefix_len, mask, hidden_states_{i}, logits under a prefix-LM mask
  gemma_generate.safetensors  prompt_ids, causal_tokens, prefix_lm_tokens, prefix_lm_sequence,
                              prefix_lm_penultimate
  paligemma.safetensors       PaliGemmaForConditionalGeneration state_dict
  pi05.safetensors            the same tensors under the LeRobot pi0.5 names, plus two unused expert tensors
  paligemma_io.safetensors    pixel_values, input_ids, token_type_ids, image_features, prefix_logits,
                              generated_tokens, generated_sequence, generated_penultimate

Regenerate (from the repository root; CPU only, a few seconds once the environment exists):

    bash scripts/setup-torch.sh && .venv-torch/bin/python scripts/make_goldens.py

The run is deterministic: fixed seed, float32 on the CPU, one thread, eager attention,
torch.use_deterministic_algorithms(True); two runs give byte-identical files (the script prints
their sha256). Weights are not HF's init (std 0.02 gives near-zero activations, which would make a
1e-4 check meaningless): every parameter is overwritten with random values scaled so activations
stay O(1), norm scales and biases included. The script asserts the activation scales, that greedy
generation does not collapse to one token, and cross-checks HF against a small independent
re-implementation written below (so the documented semantics are the ones HF computes).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
from pathlib import Path

import numpy
import safetensors
import torch
import torch.nn.functional as F
import transformers
from safetensors.torch import save_file
from torch import nn
from transformers import (
    GemmaConfig,
    GemmaForCausalLM,
    PaliGemmaConfig,
    PaliGemmaForConditionalGeneration,
    SiglipVisionConfig,
    SiglipVisionModel,
)
from transformers.masking_utils import create_causal_mask
from transformers.models.gemma.modeling_gemma import GemmaRMSNorm

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "crates" / "model" / "tests" / "goldens"
DEFAULT_SEED = 5  # chosen so that every greedy run varies and causal / prefix-LM decoding differ
TOLERANCE = 1e-4  # absolute, used by the Rust tests
SELF_CHECK_TOL = 2e-5  # HF versus the re-implementation below (same dtype, same machine)
MAX_TOTAL_BYTES = 2 * 1024 * 1024
OUTPUT_GAIN = 2.0  # weight std = gain / sqrt(fan_in) for o_proj, down_proj, out_proj, fc2 (1.0 elsewhere)
EMBED_STD = 0.3  # token embeddings (position embeddings: 0.5)
FINAL_STD = 1.0  # Gemma final norm: 1 + w ~ N(0, FINAL_STD)
MIN_GREEDY_MARGIN = 1e-3  # top-1 minus top-2 logit at every greedy step, so 1e-4 errors cannot flip a token

SIGLIP = dict(
    hidden_size=32,
    intermediate_size=64,
    num_hidden_layers=2,
    num_attention_heads=4,
    num_channels=3,
    image_size=32,
    patch_size=8,
    hidden_act="gelu_pytorch_tanh",
    layer_norm_eps=1e-6,
    attention_dropout=0.0,
    vision_use_head=False,
)
GEMMA = dict(
    vocab_size=128,
    hidden_size=32,
    intermediate_size=64,
    num_hidden_layers=3,
    num_attention_heads=4,
    num_key_value_heads=1,
    head_dim=8,
    hidden_act="gelu_pytorch_tanh",
    hidden_activation="gelu_pytorch_tanh",
    rms_norm_eps=1e-6,
    rope_theta=10000.0,
    max_position_embeddings=64,
    tie_word_embeddings=True,
    pad_token_id=0,
    bos_token_id=1,
    eos_token_id=2,
    attention_bias=False,
    attention_dropout=0.0,
)
PALIGEMMA = dict(projection_dim=32, image_token_index=127, vocab_size=128, hidden_size=32)

GEMMA_IO_PREFIX_LEN = [6, 4]
GEMMA_IO_SEQ = 10
GEMMA_PROMPT_LEN = 6
GEMMA_NEW_TOKENS = 8
PALI_TEXT_LEN = 5
PALI_NEW_TOKENS = 6
FIRST_TEXT_ID = 3  # text tokens are drawn from [3, 127): never pad (0), bos (1), eos (2) or the image id

PI05_PREFIX = "paligemma_with_expert.paligemma."
PI05_UNUSED = {
    "paligemma_with_expert.gemma_expert.model.layers.0.self_attn.q_proj.weight": (16, 32),
    "paligemma_with_expert.gemma_expert.model.norm.weight": (16,),
}


class GoldenError(RuntimeError):
    pass


def check(cond: bool, what: str) -> None:
    if not cond:
        raise GoldenError(what)


def max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a.double() - b.double()).abs().max().item()


# ---------------------------------------------------------------------------------------------
# Random weights
# ---------------------------------------------------------------------------------------------


def randomize_(model: nn.Module, gen: torch.Generator) -> int:
    """Overwrite every parameter of `model`, module by module; returns how many were written."""

    def normal(shape, std, mean=0.0):
        return torch.randn(shape, generator=gen, dtype=torch.float32) * std + mean

    done: set[int] = set()
    for mname, module in model.named_modules():
        for pname, p in module.named_parameters(recurse=False):
            if id(p) in done:
                continue  # tied alias (lm_head.weight is embed_tokens.weight)
            if isinstance(module, nn.Embedding):
                value = normal(p.shape, 0.5 if "position_embedding" in mname else EMBED_STD)
            elif isinstance(module, nn.Conv2d):
                fan_in = math.prod(p.shape[1:]) if pname == "weight" else 1
                value = normal(p.shape, 1.0 / math.sqrt(fan_in)) if pname == "weight" else normal(p.shape, 0.1)
            elif isinstance(module, nn.Linear):
                # residual-branch outputs get a larger gain so the blocks, not the token embedding, dominate
                # the residual stream (with tied embeddings a small-gain model just repeats its last token)
                gain = OUTPUT_GAIN if mname.endswith(("o_proj", "down_proj", "out_proj", "fc2")) else 1.0
                value = normal(p.shape, gain / math.sqrt(p.shape[1])) if pname == "weight" else normal(p.shape, 0.1)
            elif isinstance(module, nn.LayerNorm):
                value = normal(p.shape, 0.2, 1.0) if pname == "weight" else normal(p.shape, 0.2)
            elif isinstance(module, GemmaRMSNorm):
                # applied as (1 + w). The final norm gets 1 + w ~ N(0, 1): with tied embeddings a positive
                # scale makes every position predict its own input token, and greedy decoding then loops
                value = normal(p.shape, FINAL_STD, -1.0) if mname.endswith("model.norm") or mname == "norm" \
                    else normal(p.shape, 0.3)
            else:
                raise GoldenError(f"no randomisation rule for {type(module).__name__}.{pname}")
            with torch.no_grad():
                p.copy_(value)
            done.add(id(p))
    total = {id(p) for p in model.parameters()}
    check(done == total, "some parameters were not overwritten")
    return len(done)


def state_dict_tensors(model: nn.Module) -> dict[str, torch.Tensor]:
    # state_dict() lists tied tensors under both names; safetensors refuses shared storage, so clone.
    return {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}


def key_patterns(keys) -> list[str]:
    out = []
    for k in keys:
        parts = k.split(".")
        for i in range(len(parts) - 1):
            if parts[i] == "layers" and parts[i + 1].isdigit() and "gemma_expert" not in k:
                parts[i + 1] = "{i}"
        p = ".".join(parts)
        if p not in out:
            out.append(p)
    return out


# ---------------------------------------------------------------------------------------------
# Independent re-implementation (own code): the semantics that configs.json documents
# ---------------------------------------------------------------------------------------------


def gelu_tanh(x):
    return 0.5 * x * (1.0 + torch.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x * x * x)))


def ref_siglip(sd: dict, prefix: str, pixel_values: torch.Tensor):
    c = SIGLIP
    d, ps, heads = c["hidden_size"], c["patch_size"], c["num_attention_heads"]
    hd = d // heads
    b, ch, hgt, wid = pixel_values.shape
    gh, gw = hgt // ps, wid // ps
    # patch (r, c) -> token r * gw + c; each patch flattened in (channel, ky, kx) order like the conv weight
    patches = pixel_values.reshape(b, ch, gh, ps, gw, ps).permute(0, 2, 4, 1, 3, 5).reshape(b, gh * gw, ch * ps * ps)
    w = sd[prefix + "embeddings.patch_embedding.weight"].reshape(d, -1)
    x = patches @ w.T + sd[prefix + "embeddings.patch_embedding.bias"]
    x = x + sd[prefix + "embeddings.position_embedding.weight"][None]
    hidden = [x]

    def ln(t, name):
        return F.layer_norm(t, (d,), sd[name + ".weight"], sd[name + ".bias"], c["layer_norm_eps"])

    def lin(t, name):
        return t @ sd[name + ".weight"].T + sd[name + ".bias"]

    for i in range(c["num_hidden_layers"]):
        p = f"{prefix}encoder.layers.{i}."
        h = ln(x, p + "layer_norm1")
        q, k, v = (lin(h, p + f"self_attn.{n}_proj").reshape(b, -1, heads, hd).transpose(1, 2) for n in "qkv")
        att = torch.softmax((q @ k.transpose(-1, -2)) / math.sqrt(hd), dim=-1)
        x = x + lin((att @ v).transpose(1, 2).reshape(b, -1, d), p + "self_attn.out_proj")
        h = ln(x, p + "layer_norm2")
        x = x + lin(gelu_tanh(lin(h, p + "mlp.fc1")), p + "mlp.fc2")
        hidden.append(x)
    last = ln(x, prefix + "post_layernorm")
    return hidden, last  # hidden[i]: input of layer i (hidden[L]: raw output of the last layer)


def ref_gemma(sd: dict, prefix: str, embeds: torch.Tensor, allowed: torch.Tensor, positions: torch.Tensor):
    """embeds: raw embedding rows [B,T,H] (not yet scaled); allowed: bool [B,T,T]; positions: [B,T]."""
    c = GEMMA
    hsz, heads, kv, hd = c["hidden_size"], c["num_attention_heads"], c["num_key_value_heads"], c["head_dim"]
    b, t, _ = embeds.shape
    x = embeds * torch.tensor(math.sqrt(hsz), dtype=torch.float32)
    inv_freq = 1.0 / (c["rope_theta"] ** (torch.arange(0, hd, 2, dtype=torch.int64).float() / hd))
    ang = positions[..., None].float() * inv_freq  # [B,T,hd/2]
    cos = torch.cat([ang.cos(), ang.cos()], -1)[:, None]
    sin = torch.cat([ang.sin(), ang.sin()], -1)[:, None]

    def rope(z):
        half = z.shape[-1] // 2
        rotated = torch.cat([-z[..., half:], z[..., :half]], -1)
        return z * cos + rotated * sin

    def rms(z, name):
        z32 = z.float()
        return z32 * torch.rsqrt(z32.pow(2).mean(-1, keepdim=True) + c["rms_norm_eps"]) * (1.0 + sd[name])

    inputs = []
    for i in range(c["num_hidden_layers"]):
        inputs.append(x)
        p = f"{prefix}layers.{i}."
        h = rms(x, p + "input_layernorm.weight")
        q = (h @ sd[p + "self_attn.q_proj.weight"].T).reshape(b, t, heads, hd).transpose(1, 2)
        k = (h @ sd[p + "self_attn.k_proj.weight"].T).reshape(b, t, kv, hd).transpose(1, 2)
        v = (h @ sd[p + "self_attn.v_proj.weight"].T).reshape(b, t, kv, hd).transpose(1, 2)
        q, k = rope(q), rope(k)
        k = k.repeat_interleave(heads // kv, dim=1)
        v = v.repeat_interleave(heads // kv, dim=1)
        s = (q @ k.transpose(-1, -2)) * hd**-0.5
        s = s.masked_fill(~allowed[:, None], float("-inf"))
        o = (torch.softmax(s, -1) @ v).transpose(1, 2).reshape(b, t, heads * hd)
        x = x + o @ sd[p + "self_attn.o_proj.weight"].T
        h = rms(x, p + "post_attention_layernorm.weight")
        gate = h @ sd[p + "mlp.gate_proj.weight"].T
        up = h @ sd[p + "mlp.up_proj.weight"].T
        x = x + (gelu_tanh(gate) * up) @ sd[p + "mlp.down_proj.weight"].T
    final = rms(x, prefix + "norm.weight")
    logits = final @ sd[prefix + "embed_tokens.weight"].T
    return inputs, x, final, logits


# ---------------------------------------------------------------------------------------------
# Masks
# ---------------------------------------------------------------------------------------------


def prefix_lm_allowed(seq: int, prefix_lens) -> torch.Tensor:
    """bool [B,seq,seq]: query i may attend key j iff j < prefix_len or j <= i."""
    i = torch.arange(seq)[:, None]
    j = torch.arange(seq)[None, :]
    pl = torch.tensor(prefix_lens)[:, None, None]
    return (j < pl) | (j <= i)[None]


def additive(allowed: torch.Tensor) -> torch.Tensor:
    """The 4D form transformers 4.57.1 uses as-is with eager attention: float [B,1,Q,K], 0 or finfo.min."""
    m = torch.zeros(allowed.shape, dtype=torch.float32)
    return m.masked_fill(~allowed, torch.finfo(torch.float32).min)[:, None]


# ---------------------------------------------------------------------------------------------
# Sanity of the random model
# ---------------------------------------------------------------------------------------------


def check_scale(name: str, t: torch.Tensor, stats: dict) -> None:
    std, amax = t.float().std().item(), t.float().abs().max().item()
    stats[name] = {"std": round(std, 4), "max_abs": round(amax, 4)}
    check(0.1 <= std <= 10.0 and amax <= 60.0, f"{name}: activations out of range (std {std:.4g}, max {amax:.4g})")


def check_logits(name: str, logits: torch.Tensor, stats: dict) -> None:
    check_scale(name, logits, stats)
    top = torch.softmax(logits.float(), -1).max(-1).values.mean().item()
    stats[name]["mean_top1_prob"] = round(top, 4)
    check(top < 0.9, f"{name}: softmax saturated (mean top-1 probability {top:.3f})")


def check_margin(name: str, logits: torch.Tensor, facts: dict) -> None:
    top2 = logits.float().topk(2, dim=-1).values
    margin = (top2[..., 0] - top2[..., 1]).min().item()
    facts.setdefault("min_greedy_margin", {})[name] = round(margin, 4)
    check(margin > MIN_GREEDY_MARGIN, f"{name}: greedy margin {margin:.3g} too small")


def check_tokens(name: str, tokens: torch.Tensor, n: int) -> None:
    flat = tokens.flatten().tolist()
    check(len(flat) == n, f"{name}: expected {n} new tokens, got {len(flat)} (eos reached?)")
    check(GEMMA["eos_token_id"] not in flat and GEMMA["pad_token_id"] not in flat, f"{name}: eos or pad {flat}")
    check(len(set(flat)) >= 3, f"{name}: degenerate greedy output {flat}")


# ---------------------------------------------------------------------------------------------
# Sections
# ---------------------------------------------------------------------------------------------


def build_siglip(seed: int):
    torch.manual_seed(seed)
    cfg = SiglipVisionConfig(**SIGLIP, attn_implementation="eager")
    model = SiglipVisionModel(cfg).eval()
    randomize_(model, torch.Generator().manual_seed(seed + 1))
    return model


def siglip_section(model, seed: int, stats: dict, facts: dict):
    gen = torch.Generator().manual_seed(seed + 2)
    pixel_values = torch.rand(2, 3, 32, 32, generator=gen) * 2 - 1
    layers = model.vision_model.encoder.layers
    raw_last = {}
    hook = layers[-1].register_forward_hook(lambda m, a, o: raw_last.__setitem__("out", o))
    out = model(pixel_values=pixel_values, output_hidden_states=True)
    hook.remove()
    hs = out.hidden_states
    n = SIGLIP["num_hidden_layers"]
    check(len(hs) == n + 1, f"siglip: {len(hs)} hidden states, expected {n + 1}")
    check(torch.equal(hs[-1], out.last_hidden_state), "siglip: last hidden state is not post_layernorm output")
    check(max_diff(hs[-1], raw_last["out"]) > 1e-2, "siglip: last hidden state equals raw last-layer output")
    sd = {k: v.detach() for k, v in model.state_dict().items()}
    ref_hidden, ref_last = ref_siglip(sd, "vision_model.", pixel_values)
    for i in range(n):
        check(max_diff(hs[i], ref_hidden[i]) < SELF_CHECK_TOL, f"siglip: hidden_states[{i}] != input of layer {i}")
    check(max_diff(raw_last["out"], ref_hidden[n]) < SELF_CHECK_TOL, "siglip: raw last layer mismatch")
    check(max_diff(out.last_hidden_state, ref_last) < SELF_CHECK_TOL, "siglip: re-implementation mismatch")
    facts["siglip_hidden_states_checked"] = True
    for i, h in enumerate(hs):
        check_scale(f"siglip.hidden_states_{i}", h, stats)
    tensors = {"pixel_values": pixel_values, "last_hidden_state": out.last_hidden_state}
    tensors.update({f"hidden_states_{i}": h for i, h in enumerate(hs)})
    return tensors


def build_gemma(seed: int):
    torch.manual_seed(seed)
    cfg = GemmaConfig(**GEMMA, attn_implementation="eager")
    model = GemmaForCausalLM(cfg).eval()
    randomize_(model, torch.Generator().manual_seed(seed + 3))
    model.tie_weights()
    check(model.lm_head.weight is model.model.embed_tokens.weight, "gemma: lm_head not tied after randomising")
    return model


def gemma_io_section(model, seed: int, stats: dict, facts: dict):
    gen = torch.Generator().manual_seed(seed + 4)
    b, t = len(GEMMA_IO_PREFIX_LEN), GEMMA_IO_SEQ
    input_ids = torch.randint(FIRST_TEXT_ID, 127, (b, t), generator=gen)
    allowed = prefix_lm_allowed(t, GEMMA_IO_PREFIX_LEN)
    mask4d = additive(allowed)
    n = GEMMA["num_hidden_layers"]

    # transformers 4.57.1 returns a 4D mask untouched (masking_utils._preprocess_mask_arguments early exit)
    embeds = model.model.embed_tokens(input_ids)
    cache_position = torch.arange(t)
    same = create_causal_mask(model.config, embeds, mask4d, cache_position, None, cache_position[None])
    check(same is mask4d, "create_causal_mask did not return the custom 4D mask as-is")

    ins, outs = {}, {}
    hooks = []
    for i, layer in enumerate(model.model.layers):
        hooks.append(layer.register_forward_pre_hook(lambda m, a, i=i: ins.__setitem__(i, a[0])))
        hooks.append(layer.register_forward_hook(lambda m, a, o, i=i: outs.__setitem__(i, o)))
    out = model(input_ids=input_ids, attention_mask=mask4d, output_hidden_states=True, use_cache=False)
    for h in hooks:
        h.remove()
    hs = out.hidden_states
    check(len(hs) == n + 1, f"gemma: {len(hs)} hidden states, expected {n + 1}")
    for i in range(n):
        check(torch.equal(hs[i], ins[i]), f"gemma: hidden_states[{i}] is not the input of layer {i}")
    check(torch.equal(hs[n], model.model.norm(outs[n - 1])), "gemma: hidden_states[L] is not norm(last layer)")
    check(max_diff(hs[n], outs[n - 1]) > 1e-2, "gemma: hidden_states[L] equals raw last-layer output")
    normalizer = torch.tensor(GEMMA["hidden_size"] ** 0.5, dtype=torch.float32)
    check(torch.equal(hs[0], embeds * normalizer), "gemma: hidden_states[0] != embed * sqrt(hidden)")
    check(max_diff(out.logits, hs[n] @ model.lm_head.weight.T) < 1e-5, "gemma: logits != final @ E^T")

    sd = {k: v.detach() for k, v in model.state_dict().items()}
    positions = torch.arange(t)[None].expand(b, t)
    r_ins, r_raw, r_final, r_logits = ref_gemma(sd, "model.", embeds.detach(), allowed, positions)
    for i in range(n):
        check(max_diff(hs[i], r_ins[i]) < SELF_CHECK_TOL, f"gemma: re-implementation mismatch at layer {i} input")
    check(max_diff(out.logits, r_logits) < SELF_CHECK_TOL, "gemma: re-implementation logits mismatch")
    check(
        torch.equal(model.model.rotary_emb.inv_freq,
                    1.0 / (GEMMA["rope_theta"] ** (torch.arange(0, 8, 2, dtype=torch.int64).float() / 8))),
        "gemma: inv_freq formula",
    )
    check(model.model.layers[0].self_attn.scaling == GEMMA["head_dim"] ** -0.5, "gemma: attention scaling")

    # the mask acts as documented
    def logits_of(ids, mask=mask4d):
        return model(input_ids=ids, attention_mask=mask, use_cache=False).logits

    base = out.logits
    fut = input_ids.clone()
    fut[0, 5] = FIRST_TEXT_ID + (fut[0, 5] - FIRST_TEXT_ID + 1) % (127 - FIRST_TEXT_ID)  # prefix token (prefix 6)
    d_prefix = max_diff(logits_of(fut)[0, 0], base[0, 0])
    check(d_prefix > 1e-3, "gemma: a later prefix token does not reach an earlier prefix position")
    suf = input_ids.clone()
    suf[0, 8] = FIRST_TEXT_ID + (suf[0, 8] - FIRST_TEXT_ID + 1) % (127 - FIRST_TEXT_ID)  # suffix token of row 0
    suf[1, 5] = FIRST_TEXT_ID + (suf[1, 5] - FIRST_TEXT_ID + 1) % (127 - FIRST_TEXT_ID)  # suffix token of row 1
    ls = logits_of(suf)
    d_before = max(max_diff(ls[0, :8], base[0, :8]), max_diff(ls[1, :5], base[1, :5]))
    d_after = min(max_diff(ls[0, 8], base[0, 8]), max_diff(ls[1, 5], base[1, 5]))
    check(d_before == 0.0, f"gemma: a suffix token changed earlier positions ({d_before})")
    check(d_after > 1e-3, "gemma: a suffix token did not change its own position")
    causal_only = additive(prefix_lm_allowed(t, [0, 0]))
    d_causal = max_diff(logits_of(input_ids, causal_only), logits_of(input_ids, None))
    check(d_causal < 1e-6, "gemma: additive causal 4D mask differs from the default causal mask")
    d_bool = max_diff(logits_of(input_ids, allowed[:, None]), base)
    check(d_bool > 1e-3, "gemma: a bool 4D mask unexpectedly behaves like the additive one under eager")
    facts["gemma_mask_checks"] = {
        "later_prefix_token_changes_position_0_logits_by": round(d_prefix, 4),
        "suffix_token_changes_earlier_positions_by": d_before,
        "suffix_token_changes_its_own_position_by": round(d_after, 4),
        "additive_causal_4d_vs_default_causal_max_diff": d_causal,
        "bool_4d_mask_vs_additive_max_logit_diff": round(d_bool, 4),
    }
    for i, h in enumerate(hs):
        check_scale(f"gemma.hidden_states_{i}", h, stats)
    check_logits("gemma.logits", out.logits, stats)
    tensors = {
        "input_ids": input_ids,
        "prefix_len": torch.tensor(GEMMA_IO_PREFIX_LEN, dtype=torch.int64),
        "mask": allowed.to(torch.uint8),
        "logits": out.logits,
    }
    tensors.update({f"hidden_states_{i}": h for i, h in enumerate(hs)})
    return tensors


def greedy_prefix_lm(model, prompt: torch.Tensor, new_tokens: int) -> torch.Tensor:
    seq = prompt
    for _ in range(new_tokens):
        mask = additive(prefix_lm_allowed(seq.shape[1], [prompt.shape[1]]))
        logits = model(input_ids=seq, attention_mask=mask, use_cache=False).logits
        seq = torch.cat([seq, logits[:, -1].argmax(-1, keepdim=True)], dim=1)
    return seq[:, prompt.shape[1]:]


def gemma_generate_section(model, seed: int, stats: dict, facts: dict):
    gen = torch.Generator().manual_seed(seed + 5)
    prompt = torch.randint(FIRST_TEXT_ID, 127, (1, GEMMA_PROMPT_LEN), generator=gen)
    out = model.generate(
        input_ids=prompt, attention_mask=torch.ones_like(prompt), do_sample=False,
        max_new_tokens=GEMMA_NEW_TOKENS, pad_token_id=GEMMA["pad_token_id"], eos_token_id=GEMMA["eos_token_id"],
    )
    causal = out[:, GEMMA_PROMPT_LEN:]
    check_tokens("gemma.causal_tokens", causal, GEMMA_NEW_TOKENS)
    # the cached generate equals a plain no-cache causal greedy loop
    seq = prompt
    for _ in range(GEMMA_NEW_TOKENS):
        seq = torch.cat([seq, model(input_ids=seq, use_cache=False).logits[:, -1].argmax(-1, keepdim=True)], 1)
    check(torch.equal(seq[:, GEMMA_PROMPT_LEN:], causal), "gemma: generate() differs from a causal greedy loop")
    check_margin("gemma.causal_tokens", model(input_ids=seq, use_cache=False).logits[:, GEMMA_PROMPT_LEN - 1:-1], facts)

    prefix_tokens = greedy_prefix_lm(model, prompt, GEMMA_NEW_TOKENS)
    check_tokens("gemma.prefix_lm_tokens", prefix_tokens, GEMMA_NEW_TOKENS)
    full = torch.cat([prompt, prefix_tokens], dim=1)
    allowed = prefix_lm_allowed(full.shape[1], [GEMMA_PROMPT_LEN])
    res = model(input_ids=full, attention_mask=additive(allowed), output_hidden_states=True, use_cache=False)
    n = GEMMA["num_hidden_layers"]
    penult = res.hidden_states[n - 1][:, -1]
    # the full run reproduces the loop's choices (positions 5..12 predict the 8 generated tokens)
    check(
        torch.equal(res.logits[:, GEMMA_PROMPT_LEN - 1:-1].argmax(-1), prefix_tokens),
        "gemma: full prefix-LM run disagrees with the greedy loop",
    )
    check_margin("gemma.prefix_lm_tokens", res.logits[:, GEMMA_PROMPT_LEN - 1:-1], facts)
    sd = {k: v.detach() for k, v in model.state_dict().items()}
    r_ins, _, _, _ = ref_gemma(sd, "model.", model.model.embed_tokens(full).detach(), allowed,
                               torch.arange(full.shape[1])[None])
    check(max_diff(penult, r_ins[n - 1][:, -1]) < SELF_CHECK_TOL, "gemma: penultimate re-implementation mismatch")
    check_scale("gemma.prefix_lm_penultimate", penult, stats)
    facts["gemma_generate"] = {
        "causal_tokens": causal.flatten().tolist(),
        "prefix_lm_tokens": prefix_tokens.flatten().tolist(),
    }
    return {
        "prompt_ids": prompt,
        "causal_tokens": causal,
        "prefix_lm_tokens": prefix_tokens,
        "prefix_lm_sequence": full,
        "prefix_lm_penultimate": penult,
    }


def build_paligemma(seed: int, siglip, gemma):
    torch.manual_seed(seed)
    cfg = PaliGemmaConfig(
        vision_config=dict(SIGLIP, model_type="siglip_vision_model"),
        text_config=dict(GEMMA, model_type="gemma"),
        attn_implementation="eager",
        **PALIGEMMA,
    )
    model = PaliGemmaForConditionalGeneration(cfg).eval()
    randomize_(model, torch.Generator().manual_seed(seed + 6))  # gives the projector its values
    # the vision tower and the language model are the standalone SigLIP and Gemma weights
    model.model.vision_tower.load_state_dict(siglip.state_dict())
    model.model.language_model.load_state_dict(gemma.model.state_dict())
    model.tie_weights()
    check(model.lm_head.weight is model.model.language_model.embed_tokens.weight, "paligemma: lm_head not tied")
    check(model.config.text_config._attn_implementation == "eager", "paligemma text attention is not eager")
    check(model.config.vision_config._attn_implementation == "eager", "paligemma vision attention is not eager")
    return model


def paligemma_io_section(model, seed: int, stats: dict, facts: dict):
    gen = torch.Generator().manual_seed(seed + 7)
    n_img = (SIGLIP["image_size"] // SIGLIP["patch_size"]) ** 2
    pixel_values = torch.rand(1, 3, 32, 32, generator=gen) * 2 - 1
    text = torch.randint(FIRST_TEXT_ID, 127, (1, PALI_TEXT_LEN - 1), generator=gen)
    bos = torch.tensor([[GEMMA["bos_token_id"]]])
    input_ids = torch.cat([torch.full((1, n_img), PALIGEMMA["image_token_index"]), bos, text], dim=1)
    t = input_ids.shape[1]
    token_type_ids = torch.zeros_like(input_ids)
    ones = torch.ones_like(input_ids)
    n = GEMMA["num_hidden_layers"]
    hsz = GEMMA["hidden_size"]

    image_features = model.model.get_image_features(pixel_values)
    vis = model.model.vision_tower(pixel_values).last_hidden_state
    proj = model.model.multi_modal_projector(vis)
    check(torch.equal(image_features, proj / (hsz**0.5)), "paligemma: image features != projector(vision) / sqrt(H)")

    out = model(input_ids=input_ids, pixel_values=pixel_values, attention_mask=ones, token_type_ids=token_type_ids,
                output_hidden_states=True, use_cache=False)
    prefix_logits = out.logits
    hs = out.hidden_states
    check(len(hs) == n + 1, "paligemma: hidden state count")
    check(max_diff(hs[0][:, :n_img], proj) < 1e-5, "paligemma: image rows of the LM input != projector output")
    text_emb = model.model.language_model.embed_tokens(input_ids[:, n_img:])
    check(torch.equal(hs[0][:, n_img:], text_emb * torch.tensor(hsz**0.5, dtype=torch.float32)),
          "paligemma: text rows of the LM input != embed * sqrt(H)")
    # reference: image rows = projector / sqrt(H), text rows = embedding rows; whole prefix bidirectional;
    # RoPE positions 1..T
    sd = {k: v.detach() for k, v in model.state_dict().items()}
    _, r_vis = ref_siglip(sd, "model.vision_tower.vision_model.", pixel_values)
    r_feat = (r_vis @ sd["model.multi_modal_projector.linear.weight"].T + sd["model.multi_modal_projector.linear.bias"])
    r_feat = r_feat / math.sqrt(hsz)
    check(max_diff(image_features, r_feat) < SELF_CHECK_TOL, "paligemma: image feature re-implementation mismatch")
    r_emb = torch.cat([r_feat, text_emb.detach()], dim=1)
    full_prefix = torch.ones(1, t, t, dtype=torch.bool)
    _, _, _, r_logits = ref_gemma(sd, "model.language_model.", r_emb, full_prefix, torch.arange(1, t + 1)[None])
    check(max_diff(prefix_logits, r_logits) < SELF_CHECK_TOL, "paligemma: prefix logits re-implementation mismatch")
    _, _, _, r_logits0 = ref_gemma(sd, "model.language_model.", r_emb, full_prefix, torch.arange(0, t)[None])
    # RoPE only sees relative offsets and the LM has no absolute position table, so shifting every
    # position by one changes nothing but float rounding (recorded, not asserted)
    d_pos0 = max_diff(prefix_logits, r_logits0)
    changed = input_ids.clone()
    changed[0, -1] = FIRST_TEXT_ID + (changed[0, -1] - FIRST_TEXT_ID + 1) % (127 - FIRST_TEXT_ID)
    d_bidir = max_diff(model(input_ids=changed, pixel_values=pixel_values, attention_mask=ones,
                             token_type_ids=token_type_ids, use_cache=False).logits[0, 0], prefix_logits[0, 0])
    check(d_bidir > 1e-3, "paligemma: prefix is not bidirectional")

    gen_out = model.generate(
        input_ids=input_ids, pixel_values=pixel_values, attention_mask=ones, token_type_ids=token_type_ids,
        do_sample=False, max_new_tokens=PALI_NEW_TOKENS, pad_token_id=GEMMA["pad_token_id"],
        eos_token_id=GEMMA["eos_token_id"],
    )
    generated = gen_out[:, t:]
    check_tokens("paligemma.generated_tokens", generated, PALI_NEW_TOKENS)
    allowed = prefix_lm_allowed(gen_out.shape[1], [t])
    res = model(input_ids=gen_out, pixel_values=pixel_values, attention_mask=additive(allowed),
                output_hidden_states=True, use_cache=False)
    check(torch.equal(res.logits[:, t - 1:-1].argmax(-1), generated),
          "paligemma: full prefix-LM run (1-based positions) disagrees with generate()")
    check_margin("paligemma.generated_tokens", res.logits[:, t - 1:-1], facts)
    penult = res.hidden_states[n - 1][:, -1]
    full_emb = torch.cat([r_feat, model.model.language_model.embed_tokens(gen_out[:, n_img:]).detach()], dim=1)
    r_ins, _, _, _ = ref_gemma(sd, "model.language_model.", full_emb, allowed,
                               torch.arange(1, gen_out.shape[1] + 1)[None])
    check(max_diff(penult, r_ins[n - 1][:, -1]) < SELF_CHECK_TOL, "paligemma: penultimate re-implementation mismatch")

    check_scale("paligemma.image_features", image_features, stats)
    check_logits("paligemma.prefix_logits", prefix_logits, stats)
    check_scale("paligemma.generated_penultimate", penult, stats)
    facts["paligemma_checks"] = {
        "prefix_logits_with_0_based_positions_differ_by": d_pos0,
        "last_text_token_changes_position_0_logits_by": round(d_bidir, 4),
        "generated_tokens": generated.flatten().tolist(),
    }
    return {
        "pixel_values": pixel_values,
        "input_ids": input_ids,
        "token_type_ids": token_type_ids,
        "image_features": image_features,
        "prefix_logits": prefix_logits,
        "generated_tokens": generated,
        "generated_sequence": gen_out,
        "generated_penultimate": penult,
    }


def pi05_tensors(pali_sd: dict[str, torch.Tensor], seed: int) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in pali_sd.items():
        check(k.startswith("model.") or k == "lm_head.weight", f"unexpected PaliGemma key {k}")
        out[PI05_PREFIX + k] = v.clone()
    gen = torch.Generator().manual_seed(seed + 8)
    for k, shape in PI05_UNUSED.items():
        out[k] = torch.randn(shape, generator=gen)
    return out


# ---------------------------------------------------------------------------------------------
# configs.json
# ---------------------------------------------------------------------------------------------


def configs_json(seed, siglip, gemma, pali, keys, stats, facts) -> dict:
    n_img = (SIGLIP["image_size"] // SIGLIP["patch_size"]) ** 2
    L = GEMMA["num_hidden_layers"]
    return {
        "generator": "scripts/make_goldens.py",
        "regenerate": "bash scripts/setup-torch.sh && .venv-torch/bin/python scripts/make_goldens.py",
        "versions": {"torch": torch.__version__, "transformers": transformers.__version__,
                     "safetensors": safetensors.__version__, "numpy": numpy.__version__},
        "seed": seed,
        "dtype": "float32",
        "device": "cpu",
        "attn_implementation": "eager",
        "tolerance_abs": TOLERANCE,
        "siglip": {
            **{k: v for k, v in SIGLIP.items() if k != "attention_dropout"},
            "head_dim": SIGLIP["hidden_size"] // SIGLIP["num_attention_heads"],
            "num_patches": n_img,
            "grid": [SIGLIP["image_size"] // SIGLIP["patch_size"]] * 2,
            "patch_embedding": "Conv2d(num_channels -> hidden_size, kernel = stride = patch_size, bias), "
                               "padding valid; token index = row * grid_w + col (row-major over the grid)",
            "position_embedding": "learned table [num_patches, hidden_size] added to the patch embeddings; "
                                  "no class token",
            "attention": "non-causal, no mask, q/k/v/out projections with bias, scores scaled by "
                         "head_dim^-0.5, softmax in float32",
            "layer": "pre-norm: x += out_proj(attn(layer_norm1(x))); x += fc2(gelu_tanh(fc1(layer_norm2(x))))",
            "layer_norm": "torch LayerNorm, eps 1e-6, affine weight and bias",
            "post_layernorm": "applied to the encoder output; last_hidden_state is after it",
            "head": "none (vision_use_head false)",
        },
        "gemma": {
            **{k: v for k, v in GEMMA.items() if k != "attention_dropout"},
            "token_ids": {"pad": GEMMA["pad_token_id"], "bos": GEMMA["bos_token_id"],
                          "eos": GEMMA["eos_token_id"],
                          "note": "as configured here (pad 0, bos 1, eos 2); the real Gemma tokenizer has "
                                  "eos 1 and bos 2"},
            "activation_field": "GemmaMLP in 4.57.1 reads config.hidden_act; both hidden_act and "
                                "hidden_activation are set to gelu_pytorch_tanh",
            "embedding_normalizer": "inputs_embeds * torch.tensor(sqrt(hidden_size), dtype=float32) "
                                    "(sqrt(32) rounded to f32) before layer 0, applied to every input row",
            "rms_norm": "y = x * rsqrt(mean(x^2, -1) + eps) * (1 + w), computed in float32; weights stored "
                        "as w (zero-centred)",
            "attention": "GQA: num_attention_heads 4 query heads share num_key_value_heads 1 k/v head; no "
                         "biases; scores scaled by head_dim^-0.5 = 1/sqrt(8) (GemmaAttention.scaling; Gemma v1 "
                         "has no query_pre_attn_scalar); additive mask; softmax in float32; no soft-capping",
            "rope": {
                "variant": "rotate_half (non-interleaved): rotate_half(x) = cat(-x[..., d/2:], x[..., :d/2]); "
                           "q' = q * cos + rotate_half(q) * sin, same for k, applied before GQA expansion",
                "inv_freq": "1 / rope_theta ** (arange(0, head_dim, 2) / head_dim)  (int64 arange cast to "
                            "float32), length head_dim/2",
                "angles": "freqs = position * inv_freq; emb = cat(freqs, freqs); cos = cos(emb), "
                          "sin = sin(emb); attention_scaling 1.0 (rope_type default)",
                "positions_gemma": "0-based: position_ids = arange(T) (cache_position)",
            },
            "mlp": "down_proj(gelu_tanh(gate_proj(x)) * up_proj(x)), no biases",
            "layer": "x += o_proj(attn(input_layernorm(x))); x += mlp(post_attention_layernorm(x))",
            "final": "logits = norm(x) @ embed_tokens.weight^T (lm_head tied to embed_tokens, no bias)",
        },
        "paligemma": {
            **PALIGEMMA,
            "num_image_tokens": n_img,
            "image_token_id_in_vocab": True,
            "weights": "vision tower = siglip.safetensors, language model = gemma.safetensors (same values); "
                       "multi_modal_projector.linear: Linear(32 -> 32, bias) with its own random values",
            "get_image_features": "multi_modal_projector(vision_tower(pixel_values).last_hidden_state) / "
                                  "sqrt(text hidden_size): includes the projector AND the division by "
                                  "sqrt(32) (python float, computed in float32)",
            "embedding_merge": "inputs_embeds = embed_tokens(input_ids) (id 127 < vocab so looked up, then "
                               "overwritten); rows where input_ids == image_token_index are replaced in order by "
                               "image_features (masked_scatter); then GemmaModel multiplies ALL rows by "
                               "sqrt(hidden_size): text rows become embedding * sqrt(32), image rows become "
                               "(projector_output / sqrt(32)) * sqrt(32) = projector output (up to f32 rounding)",
            "positions": "1-based: position_ids = cache_position + 1 = 1..T in forward; generate() uses "
                         "attention_mask.cumsum(-1) - 1, then + 1 (also 1-based). RoPE depends only on "
                         "q_pos - k_pos and the LM has no absolute position table, so 0-based positions give "
                         "the same result up to float rounding (see verified.paligemma_checks); the goldens "
                         "use 1-based",
            "mask_forward": "eval (no labels): every token passed in one forward call attends to every other "
                            "(bidirectional over image + text prompt, token_type_ids ignored); later single-token "
                            "decode steps attend to all earlier keys, so prompt = bidirectional prefix and "
                            "generated tokens = causal suffix",
            "prompt": f"{n_img} image tokens (id {PALIGEMMA['image_token_index']}) then BOS "
                      f"(id {GEMMA['bos_token_id']}) then {PALI_TEXT_LEN - 1} random text ids; no newline / "
                      "separator token",
        },
        "hidden_states_indexing": {
            "length": "num_hidden_layers + 1 (SigLIP 3, Gemma 4)",
            "element_i_for_i_lt_L": "input of layer i: element 0 = embeddings (SigLIP: patch + position "
                                    "embeddings; Gemma: embed * sqrt(hidden)), element i = output of layer i-1",
            "element_L": "NOT the raw output of the last layer: check_model_inputs (utils/generic.py) replaces "
                         "it with last_hidden_state, i.e. after the final norm (Gemma: model.norm; SigLIP: "
                         "post_layernorm). The raw last-layer output is not returned.",
            "penultimate": f"hidden_states[L-1] = hidden_states[{L - 1}] = input of the last layer = output of "
                           f"layer L-2 (0-based layer {L - 2})",
        },
        "masks": {
            "prefix_lm_rule": "query i may attend key j iff j < prefix_len or j <= i (bidirectional prefix, "
                              "causal suffix)",
            "stored_as": "gemma_io mask: uint8 [B, Q, K], 1 = may attend",
            "passed_to_transformers_as": "float32 [B, 1, Q, K] additive: 0.0 where allowed, "
                                         "torch.finfo(float32).min elsewhere",
            "why": "masking_utils._preprocess_mask_arguments returns any 4D tensor as-is (create_causal_mask "
                   "early exit, no causal mask combined); PaliGemmaModel._update_causal_mask also returns a 4D "
                   "mask as-is; eager_attention_forward adds the mask to the scores, so a bool 4D mask is NOT "
                   "converted (True would add +1.0): only the additive float form is correct under eager",
        },
        "files": {
            "siglip.safetensors": "SiglipVisionModel.state_dict(); keys in weight_keys.siglip",
            "siglip_io.safetensors": "pixel_values f32 [2,3,32,32] uniform in [-1,1); hidden_states_{0..2} "
                                     "f32 [2,16,32] (see hidden_states_indexing); last_hidden_state f32 "
                                     "[2,16,32] after post_layernorm (== hidden_states_2)",
            "gemma.safetensors": "GemmaForCausalLM.state_dict(); lm_head.weight IS present (state_dict lists the "
                                 "tied tensor under both names; values identical to model.embed_tokens.weight; "
                                 "save_pretrained would drop it); keys in weight_keys.gemma",
            "gemma_io.safetensors": "input_ids i64 [2,10]; prefix_len i64 [2] = [6,4]; mask u8 [2,10,10]; "
                                    "hidden_states_{0..3} f32 [2,10,32]; logits f32 [2,10,128]; positions "
                                    "0..9; no padding",
            "gemma_generate.safetensors": (
                f"prompt_ids i64 [1,{GEMMA_PROMPT_LEN}]; causal_tokens i64 [1,{GEMMA_NEW_TOKENS}] = new tokens of "
                f"generate(do_sample=False, max_new_tokens={GEMMA_NEW_TOKENS}) (standard causal mask, KV cache; "
                "equal to a no-cache causal greedy loop); prefix_lm_tokens i64 "
                f"[1,{GEMMA_NEW_TOKENS}] = greedy loop without cache, mask prefix_len {GEMMA_PROMPT_LEN} "
                f"(prompt bidirectional, generated causal), positions 0-based; prefix_lm_sequence i64 "
                f"[1,{GEMMA_PROMPT_LEN + GEMMA_NEW_TOKENS}] = prompt + the {GEMMA_NEW_TOKENS} prefix-LM tokens; "
                "prefix_lm_penultimate f32 [1,32] = hidden_states[L-1] (input of the last layer) at the LAST "
                f"position (index {GEMMA_PROMPT_LEN + GEMMA_NEW_TOKENS - 1}, i.e. the final generated token) of "
                "one forward over prefix_lm_sequence with the prefix-LM mask (prefix_len "
                f"{GEMMA_PROMPT_LEN}), no cache, positions 0..{GEMMA_PROMPT_LEN + GEMMA_NEW_TOKENS - 1}"
            ),
            "paligemma.safetensors": "PaliGemmaForConditionalGeneration.state_dict() (lm_head.weight present, "
                                     "tied to model.language_model.embed_tokens.weight); keys in "
                                     "weight_keys.paligemma",
            "pi05.safetensors": "the paligemma.safetensors tensors renamed 'paligemma_with_expert.paligemma.' + "
                                "key, plus unused action-expert tensors " + ", ".join(
                                    f"{k} {list(s)}" for k, s in PI05_UNUSED.items()) + "; keys in weight_keys.pi05",
            "paligemma_io.safetensors": (
                f"pixel_values f32 [1,3,32,32] uniform in [-1,1); input_ids i64 [1,{n_img + PALI_TEXT_LEN}] "
                f"({n_img} x 127, BOS, {PALI_TEXT_LEN - 1} text ids); token_type_ids i64 zeros (all prefix); "
                f"image_features f32 [1,{n_img},32] = get_image_features (projector and /sqrt(32) included); "
                f"prefix_logits f32 [1,{n_img + PALI_TEXT_LEN},128] from one forward (attention_mask ones, "
                "whole prompt bidirectional, positions 1..21); generated_tokens i64 "
                f"[1,{PALI_NEW_TOKENS}] = new tokens of generate(do_sample=False, "
                f"max_new_tokens={PALI_NEW_TOKENS}); generated_sequence i64 "
                f"[1,{n_img + PALI_TEXT_LEN + PALI_NEW_TOKENS}] = prompt + generated; generated_penultimate "
                "f32 [1,32] = hidden_states[L-1] at the LAST position (final generated token) of one forward "
                "over generated_sequence with pixel_values, the prefix-LM mask with prefix_len "
                f"{n_img + PALI_TEXT_LEN} and positions 1..{n_img + PALI_TEXT_LEN + PALI_NEW_TOKENS}"
            ),
        },
        "weight_keys": keys,
        "verified": facts,
        "activation_stats": stats,
        "transformers_config": {
            "siglip": siglip.config.to_diff_dict(),
            "gemma": gemma.config.to_diff_dict(),
            "paligemma": pali.config.to_diff_dict(),
        },
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--check-only", action="store_true", help="run all checks, write nothing")
    args = ap.parse_args()

    check(torch.__version__.split("+")[0] == "2.9.0", f"torch {torch.__version__}, expected 2.9.0")
    check(transformers.__version__ == "4.57.1", f"transformers {transformers.__version__}, expected 4.57.1")
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float32)
    transformers.logging.set_verbosity_error()

    seed = args.seed
    stats: dict = {}
    facts: dict = {}
    files: dict[str, dict[str, torch.Tensor]] = {}
    with torch.no_grad():
        siglip = build_siglip(seed)
        gemma = build_gemma(seed)
        files["siglip.safetensors"] = state_dict_tensors(siglip)
        files["siglip_io.safetensors"] = siglip_section(siglip, seed, stats, facts)
        files["gemma.safetensors"] = state_dict_tensors(gemma)
        files["gemma_io.safetensors"] = gemma_io_section(gemma, seed, stats, facts)
        files["gemma_generate.safetensors"] = gemma_generate_section(gemma, seed, stats, facts)
        pali = build_paligemma(seed, siglip, gemma)
        files["paligemma.safetensors"] = state_dict_tensors(pali)
        files["pi05.safetensors"] = pi05_tensors(files["paligemma.safetensors"], seed)
        files["paligemma_io.safetensors"] = paligemma_io_section(pali, seed, stats, facts)

    check("lm_head.weight" in files["gemma.safetensors"], "gemma state_dict lacks lm_head.weight")
    check(torch.equal(files["gemma.safetensors"]["lm_head.weight"],
                      files["gemma.safetensors"]["model.embed_tokens.weight"]), "lm_head != embed_tokens")
    keys = {
        "siglip": key_patterns(files["siglip.safetensors"]),
        "gemma": key_patterns(files["gemma.safetensors"]),
        "paligemma": key_patterns(files["paligemma.safetensors"]),
        "pi05": key_patterns(files["pi05.safetensors"]),
    }
    config = configs_json(seed, siglip, gemma, pali, keys, stats, facts)
    if args.check_only:
        print(json.dumps({"seed": seed, "verified": facts, "activation_stats": stats}, indent=1))
        return 0

    args.out.mkdir(parents=True, exist_ok=True)
    # one metadata entry only: safetensors writes the metadata map in hash order, so several entries
    # would make the header (and the file's sha256) differ from run to run
    metadata = {"generator": f"scripts/make_goldens.py seed={seed} torch={torch.__version__} "
                             f"transformers={transformers.__version__}"}
    written = []
    for name, tensors in files.items():
        path = args.out / name
        save_file({k: v.detach().clone().contiguous() for k, v in tensors.items()}, str(path), metadata=metadata)
        path.chmod(0o644)  # safetensors creates files 0600
        written.append(path)
    cpath = args.out / "configs.json"
    cpath.write_text(json.dumps(config, indent=2) + "\n")
    written.append(cpath)

    total = 0
    for path in sorted(written + [args.out / "README.md"]):
        if not path.exists():
            continue
        data = path.read_bytes()
        total += len(data)
        print(f"{hashlib.sha256(data).hexdigest()}  {len(data):>8}  {path.relative_to(ROOT)}")
    print(f"total {total} bytes ({total / 1024:.1f} KiB) in {args.out.relative_to(ROOT)}")
    check(total < MAX_TOTAL_BYTES, f"goldens are {total} bytes, over the {MAX_TOTAL_BYTES} budget")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except GoldenError as e:
        print(f"make_goldens: check failed: {e}", file=sys.stderr)
        sys.exit(1)
