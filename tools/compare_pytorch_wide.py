#!/usr/bin/env python3
"""Full-width pieces of the 7B model, PyTorch (eager, CPU) vs trackvla, side by side in
one run on the same machine and thread count; prints per-piece medians and the ratios.

    /tmp/pyref/bin/python tools/compare_pytorch_wide.py [--threads 2] [--repeat 5] [--rounds 2] [--json]

Pieces (what one tracking step of the real model is made of):
  - one EVA ViT-g block over 257 tokens (timm `EvaBlock`, width 1408, 16 heads, MLP 6144);
  - one LLaMA-7B decoder layer over a 276-token prefill (transformers `LlamaDecoderLayer`,
    width 4096, 32 heads, MLP 11008, causal SDPA);
  - one VQA decode token through one layer + the LM head (PyTorch: a decoder layer on one
    token with a KV cache of 276, then the 32000 × 4096 head).
PyTorch runs each in f32 and bf16 (oneDNN picks AVX-512 BF16 or AMX where the CPU has
them). trackvla runs `trackvla profile --model trackvla-7b` with 1 and with 2 vision/LLM
layers per dtype; a piece's time is the difference (so the patch embedding, pooling,
embedding lookup and final norm drop out). trackvla's bf16 on a CPU with the packed
kernel is bf16 linear weights over f32 activations (docs/PERFORMANCE.md).
The two sides alternate for `--rounds` rounds; each time is the best of the rounds, and the
ratio column is the median over rounds of (trackvla's faster dtype / PyTorch's faster dtype)
within a round, the two measured minutes apart (this machine's speed drifts by 30 % and more
between minutes: a ratio within a round is the steadier figure).
Random weights (std 0.02) on both sides: times do not depend on the values.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import torch  # noqa: E402

TOKENS_VISION = 257
TOKENS_PREFILL = 276


def timed(fn, repeat):
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def eva_block(dtype):
    from timm.models.eva import EvaBlock

    torch.manual_seed(0)
    blk = EvaBlock(dim=1408, num_heads=16, qkv_bias=True, mlp_ratio=6144 / 1408, num_prefix_tokens=1)
    blk = blk.to(dtype).eval()
    x = torch.randn(1, TOKENS_VISION, 1408).to(dtype)
    return lambda: blk(x)


def llama_parts(dtype):
    from transformers import LlamaConfig
    from transformers.models.llama.modeling_llama import LlamaDecoderLayer, LlamaRotaryEmbedding

    cfg = LlamaConfig(
        hidden_size=4096,
        intermediate_size=11008,
        num_attention_heads=32,
        num_key_value_heads=32,
        num_hidden_layers=1,
        vocab_size=32000,
        max_position_embeddings=4096,
    )
    cfg._attn_implementation = "sdpa"
    torch.manual_seed(0)
    layer = LlamaDecoderLayer(cfg, layer_idx=0).to(dtype).eval()
    for p in layer.parameters():
        p.data.normal_(0, 0.02)
    rope = LlamaRotaryEmbedding(cfg)
    x = torch.randn(1, TOKENS_PREFILL, 4096).to(dtype)
    pos = torch.arange(TOKENS_PREFILL).unsqueeze(0)
    cos, sin = rope(x, pos)

    def prefill():
        return layer(x, attention_mask=None, position_embeddings=(cos, sin))

    # Decode: one token attending to 276 cached keys/values, then the LM head.
    head = torch.nn.Linear(4096, 32000, bias=False).to(dtype).eval()
    head.weight.data.normal_(0, 0.02)
    attn = layer.self_attn
    k_cache = torch.randn(1, 32, TOKENS_PREFILL, 128).to(dtype)
    v_cache = torch.randn(1, 32, TOKENS_PREFILL, 128).to(dtype)
    x1 = torch.randn(1, 1, 4096).to(dtype)
    p1 = torch.tensor([[TOKENS_PREFILL]])
    cos1, sin1 = rope(x1, p1)

    def decode():
        from transformers.models.llama.modeling_llama import apply_rotary_pos_emb

        h = layer.input_layernorm(x1)
        q = attn.q_proj(h).view(1, 1, 32, 128).transpose(1, 2)
        k = attn.k_proj(h).view(1, 1, 32, 128).transpose(1, 2)
        v = attn.v_proj(h).view(1, 1, 32, 128).transpose(1, 2)
        q, k = apply_rotary_pos_emb(q, k, cos1, sin1)
        k = torch.cat([k_cache, k], 2)
        v = torch.cat([v_cache, v], 2)
        o = torch.nn.functional.scaled_dot_product_attention(q, k, v)
        h2 = x1 + attn.o_proj(o.transpose(1, 2).reshape(1, 1, 4096))
        h2 = h2 + layer.mlp(layer.post_attention_layernorm(h2))
        return head(h2).argmax(-1)

    return prefill, decode


def pytorch_round(repeat):
    out = {}
    with torch.inference_mode():
        for name, dt in (("f32", torch.float32), ("bf16", torch.bfloat16)):
            out[f"vision_block_{name}"] = timed(eva_block(dt), repeat)
            prefill, decode = llama_parts(dt)
            out[f"llm_layer_{name}"] = timed(prefill, repeat)
            out[f"vqa_layer_head_{name}"] = timed(decode, repeat)
    return out


def trackvla_profile(binary, layers, dtype, repeat, threads):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    cmd = [
        binary, "profile", "--model", "trackvla-7b", "--device", "cpu", "--dtype", dtype,
        "--vision-layers", str(layers), "--llm-layers", str(layers),
        "--repeat", str(repeat), "--json",
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    line = [l for l in res.stdout.splitlines() if l.startswith("{")][-1]
    return json.loads(line)


def trackvla_round(binary, repeat, threads):
    out = {}
    for dt in ("f32", "bf16"):
        one = trackvla_profile(binary, 1, dt, repeat, threads)
        two = trackvla_profile(binary, 2, dt, repeat, threads)
        out[f"vision_block_{dt}"] = two["vision_per_frame_ms"] - one["vision_per_frame_ms"]
        out[f"llm_layer_{dt}"] = two["llm_prefill_ms"] - one["llm_prefill_ms"]
        # One layer and the LM head: the one-layer token minus its embedding
        # lookup and final norm, which are noise at this scale.
        out[f"vqa_layer_head_{dt}"] = one["vqa_token_ms"]
        out[f"kernel_{dt}"] = one.get("cpu_kernel")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--binary", default=str(ROOT / "target/release/trackvla"))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    py, tv = [], []
    for _ in range(args.rounds):
        py.append(pytorch_round(args.repeat))
        tv.append(trackvla_round(args.binary, args.repeat, args.threads))
    best = lambda rounds, k: min(r[k] for r in rounds)  # noqa: E731

    rows = []
    for piece in ("vision_block", "llm_layer", "vqa_layer_head"):
        p32, p16 = best(py, f"{piece}_f32"), best(py, f"{piece}_bf16")
        t32, t16 = best(tv, f"{piece}_f32"), best(tv, f"{piece}_bf16")
        per_round = sorted(
            min(t[f"{piece}_f32"], t[f"{piece}_bf16"]) / min(p[f"{piece}_f32"], p[f"{piece}_bf16"])
            for p, t in zip(py, tv)
        )
        rows.append(
            {
                "piece": piece,
                "pytorch_f32_ms": p32,
                "pytorch_bf16_ms": p16,
                "trackvla_f32_ms": t32,
                "trackvla_bf16_ms": t16,
                "trackvla_over_fastest_pytorch": statistics.median(per_round),
                "per_round_ratios": per_round,
            }
        )
    report = {
        "torch": torch.__version__,
        "threads": args.threads,
        "repeat": args.repeat,
        "rounds": args.rounds,
        "cpu_kernel": tv[0].get("kernel_bf16"),
        "rows": rows,
        "pytorch_rounds": py,
        "trackvla_rounds": tv,
    }
    if args.json:
        print(json.dumps(report, indent=1))
        return
    print(f"torch {torch.__version__}, {args.threads} threads, median of {args.repeat}, "
          f"better of {args.rounds} alternating rounds; trackvla kernel: {report['cpu_kernel']}")
    print(f"{'piece':16} {'torch f32':>10} {'torch bf16':>11} {'tv f32':>9} {'tv bf16':>9} "
          f"{'tv/best torch':>14}  per round")
    for r in rows:
        rounds = " ".join(f"{x:.2f}" for x in r["per_round_ratios"])
        print(f"{r['piece']:16} {r['pytorch_f32_ms']:10.1f} {r['pytorch_bf16_ms']:11.1f} "
              f"{r['trackvla_f32_ms']:9.1f} {r['trackvla_bf16_ms']:9.1f} "
              f"{r['trackvla_over_fastest_pytorch']:14.2f}  {rounds}")


if __name__ == "__main__":
    sys.exit(main())
