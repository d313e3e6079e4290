#!/usr/bin/env python3
"""Generate the small reference fixtures under tests/fixtures/ for trackvla-rs.

Run by hand (never from CI; the outputs are committed):

    /tmp/pyref/bin/python tools/gen_fixtures.py

Needs: torch (CPU), transformers, timm, diffusers, safetensors, tokenizers, sentencepiece,
pillow, numpy.  Deterministic: every random draw comes from its own seeded
torch.Generator, torch runs single-threaded in float32, PNG/JPEG come from PIL.

The contract is docs/SPEC.md.  Each pipeline stage is computed here by an
independent peer library, so the Rust port is checked against someone else's maths, not
against a transcription of itself:

  stage                    peer that computes the reference
  -----------------------  ------------------------------------------------------------------
  1.1 preprocess           PIL: Image.open -> convert("RGB") -> resize(short side 224, long side
                           int(224*long/short), Image.BICUBIC) -> center crop (top/left =
                           int(round((size-224)/2))) -> uint8/255 -> (x-mean)/std, f32, CHW;
                           asserted bit-equal to transformers' CLIPImageProcessorPil.
  1.2 vision encoder       timm.models.eva.Eva (abs pos-emb, fused qkv with q_bias/v_bias,
                           pre-LN, erf GELU, LayerNorm eps 1e-6); final norm replaced by
                           Identity; output forward_features(x)[:, 1:] (CLS dropped).  timm's
                           parameter names are asserted equal to the LAVIS names of SPEC 2.
  1.3 grid pooling         torch.nn.functional.avg_pool2d on the 16x16 grid.
  1.4 projector            nn.Sequential(Linear, GELU(erf), Linear) -> model.mm_projector.{0,2}.
  1.5 prompt               `tokenizers` (Python) on the checkpoint's tokenizer.json, one
                           encode(chunk, add_special_tokens=False) per text chunk, BOS once.
                           For the SentencePiece-only Uni-NaVid folder the same ids are also
                           re-derived with the `sentencepiece` library (markers split off).
  1.6 LLM                  transformers LlamaModel (last_hidden_state[0, -1], i.e. after the
                           final RMSNorm); VQA with LlamaForCausalLM.generate(greedy), checked
                           against a plain no-cache argmax loop (which also gives the margins).
  1.7 action head          a direct PyTorch transcription of SPEC 1.7 (class ActionHead below;
                           there is no public peer for the whole head).  Its sinusoid is checked
                           against diffusers' get_timestep_embedding and its attention against
                           torch.nn.MultiheadAttention.
  1.8 DDIM                 diffusers DDIMScheduler: alphas_cumprod for the schedule and .step()
                           (eta 0, clip_sample, use_clipped_model_output, final alpha 1) runs the
                           truncated loop [10, 0]; the SPEC 1.8 formulas are re-evaluated by hand
                           alongside and must agree to 1e-5.

Outputs (all paths relative to tests/fixtures/):
  frames/000.png..039.png   40 synthetic 64x48 RGB frames;  frames/nonsquare.jpg 300x200 q85 4:4:4
  ckpt-f32/                 SPEC 2 checkpoint, f32, tied embeddings, single model.safetensors
  ckpt-bf16-sharded/        same architecture, other weights, bf16, 2 shards + index, untied
  uninavid/                 Uni-NaVid/LLaVA-style HF folder (f16 .bin shards, tokenizer.model
                            only, separate LAVIS eva_vit_g.pth); VQA only
  expected/*.safetensors    SPEC 3 dump tensors per case (f32; ids i64)
  expected/cases.json       what each case runs (checkpoint, frames, text, noise, ...)

Uni-NaVid facts used for uninavid/ (researched from public sources; see report):
  * config.json of the released checkpoint (uninavid-7b-full-224-video-fps-1-grid-2) is a
    LLaMA config (model_type "llava", architectures ["LlavaLlamaAttForCausalLM"]) plus the
    LLaMA-VID style multimodal keys written by UniNaVIDMetaModel.initialize_vision_modules and
    train.py: mm_vision_tower, image_processor, compress_type, run_type, use_mm_proj,
    mm_projector_type, mm_hidden_size, mm_vision_select_layer, mm_vision_select_feature,
    max_token, image_aspect_ratio, image_grid_pinpoints, tune_mm_mlp_adapter,
    freeze_mm_mlp_adapter, mm_use_im_start_end, mm_use_im_patch_token.
    Sources: jzhzhang/Uni-NaVid uninavid/model/uninavid_arch.py, language_model/
    llava_llama_vid.py, train/train.py, scripts/uninavid_stage_1.sh (copies in the forks
    Jiseon-Klm/Uni-NaVid and Sun-Season/Uni-NaVid_waypoints).
  * mm_vision_tower is the CWD-relative path "./model_zoo/eva_vit_g.pth" (existence-checked by
    build_vision_tower) and image_processor "./uninavid/processor/clip-patch14-224" (a folder of
    the code checkout).  eva_vit_g.pth is not in the HF repo; it is LLaMA-VID's / LAVIS's
    EVA ViT-g (model_zoo/LAVIS/eva_vit_g.pth), a plain state dict with LAVIS names.
  * the vision tower is EVAVisionTowerLavis(.vision_tower = LAVIS VisionTransformer): img_size
    from the processor (224), patch 14, width 1408, depth 39, heads 1408//88 = 16, mlp_ratio
    4.3637, qkv_bias, LayerNorm eps 1e-6, no final norm; no vision config in config.json.
  * the HF shards DO contain the frozen tower under model.vision_tower.vision_tower.<LAVIS name>
    (jzhzhang/Uni-NaVid issue #12 lists them as "weights not used"; train.py saves the whole
    state_dict) and the projector under model.mm_projector.{0,2}.*  At load time the shard copy
    is ignored (delay_load) and the tower is read from eva_vit_g.pth.
  * pooling: compress_type "grid:2" -> 2x2 coarse tokens; the fine grid 8x8 is hard-coded.
"""

import json
import math
import os
import re
import shutil
import sys
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image, ImageDraw

import sentencepiece as spm
import timm.models.eva as timm_eva
from diffusers import DDIMScheduler
from safetensors.torch import save_file
from tokenizers import Tokenizer
from transformers import LlamaConfig, LlamaForCausalLM

torch.set_num_threads(1)
torch.use_deterministic_algorithms(True)
torch.manual_seed(0)  # nothing below uses the global RNG; set anyway

ROOT = Path(__file__).resolve().parent.parent
FIX = ROOT / "tests" / "fixtures"
TOKDIR = FIX / "vicuna-tokenizer"

CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
CLIP_STD = [0.26862954, 0.26130258, 0.27577711]
SYSTEM = ("A chat between a curious user and an artificial intelligence assistant. "
          "The assistant gives helpful, detailed, and polite answers to the user's questions.")
MARKERS = ["<video_special>", "</video_special>", "<image_special>", "</image_special>",
           "<image_sep>", "[Track]", "[Navigation]"]
BOS, EOS = 1, 2
LLM_OUT_GAIN = 6.0  # std gain of o_proj / down_proj (see build_llm)

# --------------------------------------------------------------------------------------------
# configuration of the tiny checkpoints
# --------------------------------------------------------------------------------------------


def tiny_config(tie):
    return {
        "vision": {
            "image_size": 224, "patch_size": 14, "hidden_size": 48, "num_layers": 2, "num_heads": 4,
            "intermediate_size": 96, "layer_norm_eps": 1e-6,
            "image_mean": CLIP_MEAN, "image_std": CLIP_STD,
        },
        "pooling": {"fine_grid": 8, "coarse_grid": 2},
        "projector": {"type": "mlp2x_gelu"},
        "llm": {
            "vocab_size": 32007, "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2,
            "num_attention_heads": 4, "num_key_value_heads": 2, "rms_norm_eps": 1e-5,
            "rope_theta": 10000.0, "max_position_embeddings": 1024, "bos_token_id": BOS,
            "eos_token_id": EOS, "tie_word_embeddings": tie,
        },
        "action_head": {
            "hidden_size": 32, "num_layers": 2, "num_heads": 4, "num_anchors": 40, "num_waypoints": 10,
            "traj_offset": [1.0, 0.0, 0.0], "traj_scale": [2.0, 1.0, 0.5],
            "train_timesteps": 1000, "beta_schedule": "scaled_linear", "beta_start": 0.00085,
            "beta_end": 0.012, "infer_start_t": 10, "denoise_steps": 2, "waypoint_dt": 0.2,
        },
        "history_frames": 32,
        "max_new_tokens": 8,
    }


# --------------------------------------------------------------------------------------------
# random initialisation helpers (each component gets its own generator)
# --------------------------------------------------------------------------------------------


def randn(shape, gen, std=1.0, mean=0.0):
    return torch.randn(shape, generator=gen, dtype=torch.float32) * std + mean


@torch.no_grad()
def init_linear(lin, gen, gain=1.0, bias_std=0.1):
    lin.weight.copy_(randn(lin.weight.shape, gen, gain / math.sqrt(lin.weight.shape[1])))
    if lin.bias is not None:
        lin.bias.copy_(randn(lin.bias.shape, gen, bias_std))


@torch.no_grad()
def init_norm(norm, gen):
    norm.weight.copy_(randn(norm.weight.shape, gen, 0.1, 1.0))
    if getattr(norm, "bias", None) is not None:
        norm.bias.copy_(randn(norm.bias.shape, gen, 0.1))


# --------------------------------------------------------------------------------------------
# 1.2 vision encoder: timm Eva
# --------------------------------------------------------------------------------------------

LAVIS_BLOCK_KEYS = ["norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.q_bias", "attn.v_bias",
                    "attn.proj.weight", "attn.proj.bias", "norm2.weight", "norm2.bias",
                    "mlp.fc1.weight", "mlp.fc1.bias", "mlp.fc2.weight", "mlp.fc2.bias"]


def build_vision(vcfg, seed):
    C = vcfg["hidden_size"]
    m = timm_eva.Eva(
        img_size=vcfg["image_size"], patch_size=vcfg["patch_size"], in_chans=3, num_classes=0,
        global_pool="token", embed_dim=C, depth=vcfg["num_layers"], num_heads=vcfg["num_heads"],
        mlp_ratio=vcfg["intermediate_size"] / C, qkv_bias=True, qkv_fused=True,
        use_abs_pos_emb=True, use_rot_pos_emb=False, init_values=None, class_token=True,
        norm_layer=partial(nn.LayerNorm, eps=vcfg["layer_norm_eps"]),
    )
    m.norm = nn.Identity()
    m.fc_norm = nn.Identity()
    m.head = nn.Identity()
    m.eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        m.cls_token.copy_(randn(m.cls_token.shape, gen, 0.2))
        m.pos_embed.copy_(randn(m.pos_embed.shape, gen, 0.2))
        w = m.patch_embed.proj.weight
        w.copy_(randn(w.shape, gen, 1.0 / math.sqrt(w[0].numel())))
        m.patch_embed.proj.bias.copy_(randn(m.patch_embed.proj.bias.shape, gen, 0.1))
        for blk in m.blocks:
            init_norm(blk.norm1, gen)
            init_norm(blk.norm2, gen)
            init_linear(blk.attn.qkv, gen)
            blk.attn.q_bias.copy_(randn(blk.attn.q_bias.shape, gen, 0.1))
            blk.attn.v_bias.copy_(randn(blk.attn.v_bias.shape, gen, 0.1))
            init_linear(blk.attn.proj, gen)
            init_linear(blk.mlp.fc1, gen)
            init_linear(blk.mlp.fc2, gen)
    # timm's names must be exactly the LAVIS names of SPEC 2 (nothing else, e.g. no k_bias)
    expect = {"cls_token", "pos_embed", "patch_embed.proj.weight", "patch_embed.proj.bias"}
    for i in range(vcfg["num_layers"]):
        expect |= {f"blocks.{i}.{k}" for k in LAVIS_BLOCK_KEYS}
    got = set(m.state_dict().keys())
    assert got == expect, (sorted(got - expect), sorted(expect - got))
    return m


def vision_state(m):
    return {k: v.detach().clone().contiguous() for k, v in m.state_dict().items()}


# --------------------------------------------------------------------------------------------
# 1.4 projector
# --------------------------------------------------------------------------------------------


def build_projector(C, D, seed):
    p = nn.Sequential(nn.Linear(C, D), nn.GELU(), nn.Linear(D, D))
    gen = torch.Generator().manual_seed(seed)
    init_linear(p[0], gen)
    init_linear(p[2], gen)
    return p.eval()


# --------------------------------------------------------------------------------------------
# 1.6 LLM: transformers Llama
# --------------------------------------------------------------------------------------------


def build_llm(lcfg, seed):
    cfg = LlamaConfig(
        vocab_size=lcfg["vocab_size"], hidden_size=lcfg["hidden_size"],
        intermediate_size=lcfg["intermediate_size"], num_hidden_layers=lcfg["num_hidden_layers"],
        num_attention_heads=lcfg["num_attention_heads"], num_key_value_heads=lcfg["num_key_value_heads"],
        rms_norm_eps=lcfg["rms_norm_eps"], rope_theta=lcfg["rope_theta"],
        max_position_embeddings=lcfg["max_position_embeddings"], bos_token_id=lcfg["bos_token_id"],
        eos_token_id=lcfg["eos_token_id"], tie_word_embeddings=lcfg["tie_word_embeddings"],
        hidden_act="silu", attn_implementation="eager",
    )
    m = LlamaForCausalLM(cfg).eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        m.model.embed_tokens.weight.copy_(randn(m.model.embed_tokens.weight.shape, gen, 1.0))
        for layer in m.model.layers:
            a, f = layer.self_attn, layer.mlp
            for lin in [a.q_proj, a.k_proj, a.v_proj, f.gate_proj, f.up_proj]:
                init_linear(lin, gen)
            # strong residual branches: with tied embeddings of std 1 a weak stack would just
            # echo the last input token in greedy decoding
            for lin in [a.o_proj, f.down_proj]:
                init_linear(lin, gen, gain=LLM_OUT_GAIN)
            init_norm(layer.input_layernorm, gen)
            init_norm(layer.post_attention_layernorm, gen)
        init_norm(m.model.norm, gen)
        if not lcfg["tie_word_embeddings"]:
            m.lm_head.weight.copy_(randn(m.lm_head.weight.shape, gen, 1.0))
    assert (m.lm_head.weight is m.model.embed_tokens.weight) == lcfg["tie_word_embeddings"]
    return m


def llm_state(m, tie):
    names = {n for n, _ in m.named_parameters()}
    sd = {}
    for k, v in m.state_dict().items():
        if k == "lm_head.weight" and tie:
            continue
        assert k in names or k == "lm_head.weight", f"unexpected buffer {k}"
        sd[k] = v.detach().clone().contiguous()
    return sd


# --------------------------------------------------------------------------------------------
# 1.7 action head: direct transcription of SPEC 1.7 (no public peer exists)
# --------------------------------------------------------------------------------------------


def timestep_sinusoid(t, dim=256, max_period=10000.0):
    """DiT TimestepEmbedder.timestep_embedding: [cos(t*f), sin(t*f)], f_i = max_period^(-i/half)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class TEmbedder(nn.Module):
    def __init__(self, H):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(256, H), nn.SiLU(), nn.Linear(H, H))

    def forward(self, t):
        return self.mlp(timestep_sinusoid(t))


class HeadAttention(nn.Module):
    def __init__(self, H, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(H, 3 * H)
        self.proj = nn.Linear(H, H)

    def forward(self, x):
        B, N, H = x.shape
        hd = H // self.heads
        qkv = self.qkv(x).reshape(B, N, 3, self.heads, hd).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        att = torch.softmax((q * hd ** -0.5) @ k.transpose(-2, -1), dim=-1)
        return self.proj((att @ v).transpose(1, 2).reshape(B, N, H))


class HeadMlp(nn.Module):
    def __init__(self, H):
        super().__init__()
        self.fc1 = nn.Linear(H, 4 * H)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(4 * H, H)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class HeadBlock(nn.Module):
    def __init__(self, H, heads):
        super().__init__()
        self.norm1 = nn.LayerNorm(H, eps=1e-6)
        self.attn = HeadAttention(H, heads)
        self.norm2 = nn.LayerNorm(H, eps=1e-6)
        self.mlp = HeadMlp(H)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class ActionHead(nn.Module):
    def __init__(self, D, acfg):
        super().__init__()
        H, M, Nw = acfg["hidden_size"], acfg["num_anchors"], acfg["num_waypoints"]
        self.M, self.Nw = M, Nw
        self.cond_proj = nn.Linear(D, H)
        self.t_embedder = TEmbedder(H)
        self.x_embedder = nn.Linear(Nw * 3, H)
        self.blocks = nn.ModuleList([HeadBlock(H, acfg["num_heads"]) for _ in range(acfg["num_layers"])])
        self.norm_final = nn.LayerNorm(H, eps=1e-6)
        self.traj_head = nn.Linear(H, Nw * 3)
        self.score_head = nn.Linear(H, 1)
        self.register_buffer("anchors", torch.zeros(M, Nw, 3))

    def forward(self, h, x, t):
        """h (D,), x (M, Nw, 3) normalised noisy trajectories, t int -> (x0 (M,Nw,3), score (M,))."""
        cond = self.cond_proj(h)[None]                                      # (1, H)
        temb = self.t_embedder(torch.tensor([t]))                            # (1, H)
        xe = self.x_embedder(x.reshape(self.M, self.Nw * 3))                 # (M, H)
        seq = torch.cat([cond, temb, xe], dim=0)[None]                       # (1, M+2, H)
        for blk in self.blocks:
            seq = blk(seq)
        out = self.norm_final(seq)[0, 2:]                                    # (M, H)
        return self.traj_head(out).reshape(self.M, self.Nw, 3), self.score_head(out)[:, 0]


def make_anchors(M, Nw, dt, gen):
    """Plausible un-normalised anchors: unicycle rollouts, x forward up to ~3 m, small y, theta."""
    v = torch.rand(M, generator=gen, dtype=torch.float64) * 1.3 + 0.2          # m/s
    w = (torch.rand(M, generator=gen, dtype=torch.float64) - 0.5) * 1.0        # rad/s
    out = torch.zeros(M, Nw, 3, dtype=torch.float64)
    x = torch.zeros(M, dtype=torch.float64)
    y = torch.zeros(M, dtype=torch.float64)
    th = torch.zeros(M, dtype=torch.float64)
    for k in range(Nw):
        x = x + v * torch.cos(th) * dt
        y = y + v * torch.sin(th) * dt
        th = th + w * dt
        out[:, k, 0], out[:, k, 1], out[:, k, 2] = x, y, th
    return out.float()


def build_action_head(D, acfg, seed):
    head = ActionHead(D, acfg).eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        init_linear(head.cond_proj, gen)
        init_linear(head.t_embedder.mlp[0], gen)
        init_linear(head.t_embedder.mlp[2], gen)
        init_linear(head.x_embedder, gen)
        for blk in head.blocks:
            init_norm(blk.norm1, gen)
            init_linear(blk.attn.qkv, gen)
            init_linear(blk.attn.proj, gen)
            init_norm(blk.norm2, gen)
            init_linear(blk.mlp.fc1, gen)
            init_linear(blk.mlp.fc2, gen)
        init_norm(head.norm_final, gen)
        init_linear(head.traj_head, gen, gain=0.5)   # mostly inside [-1, 1], a few clipped
        init_linear(head.score_head, gen, gain=3.0)   # well-separated anchor scores
        head.anchors.copy_(make_anchors(head.M, head.Nw, acfg["waypoint_dt"], gen))
    check_head_peers(head)
    return head


def ddim_timesteps(start, steps):
    if steps == 1:
        return [start]
    return [int(round(start - k * start / (steps - 1))) for k in range(steps)]


@torch.no_grad()
def check_head_peers(head):
    """Pieces of the hand-written head that do have peers: the DiT sinusoid against diffusers'
    get_timestep_embedding(flip_sin_to_cos=True, downscale_freq_shift=0), the attention against
    torch.nn.MultiheadAttention (in_proj rows [q; k; v], heads contiguous)."""
    from diffusers.models.embeddings import get_timestep_embedding
    t = torch.tensor([0, 1, 10, 999])
    ref = get_timestep_embedding(t, 256, flip_sin_to_cos=True, downscale_freq_shift=0, max_period=10000)
    assert (timestep_sinusoid(t) - ref).abs().max() < 1e-6
    x = randn((1, head.M + 2, head.cond_proj.out_features), torch.Generator().manual_seed(5))
    for blk in head.blocks:
        H = x.shape[-1]
        mha = nn.MultiheadAttention(H, blk.attn.heads, batch_first=True).eval()
        mha.in_proj_weight.copy_(blk.attn.qkv.weight)
        mha.in_proj_bias.copy_(blk.attn.qkv.bias)
        mha.out_proj.weight.copy_(blk.attn.proj.weight)
        mha.out_proj.bias.copy_(blk.attn.proj.bias)
        ref = mha(x, x, x, need_weights=False)[0]
        assert (blk.attn(x) - ref).abs().max() < 1e-5


@torch.no_grad()
def run_action(head, acfg, h, noise):
    """Truncated DDIM of SPEC 1.8.  Executed with diffusers' DDIMScheduler.step (eta 0,
    prediction_type sample, clip_sample to [-1,1], eps re-derived from the clipped x0 =
    use_clipped_model_output, final alpha 1); the SPEC formulas are re-evaluated by hand and
    must agree."""
    sched = DDIMScheduler(num_train_timesteps=acfg["train_timesteps"], beta_start=acfg["beta_start"],
                          beta_end=acfg["beta_end"], beta_schedule=acfg["beta_schedule"],
                          prediction_type="sample", clip_sample=True, clip_sample_range=1.0,
                          set_alpha_to_one=True)
    abar = sched.alphas_cumprod.to(torch.float32)
    off = torch.tensor(acfg["traj_offset"], dtype=torch.float32)
    scale = torch.tensor(acfg["traj_scale"], dtype=torch.float32)
    ts = ddim_timesteps(acfg["infer_start_t"], acfg["denoise_steps"])
    assert ts == [10, 0], ts
    # diffusers steps from t to t - T // num_inference_steps: 100 steps of 10 -> 10 -> 0 -> "-10"
    sched.set_timesteps(acfg["train_timesteps"] // (ts[0] - ts[1]))
    a = (head.anchors - off) / scale
    x = abar[ts[0]].sqrt() * a + (1 - abar[ts[0]]).sqrt() * noise
    x_hand = x.clone()
    x0 = score = None
    for i, t in enumerate(ts):
        raw, score = head(h, x, t)
        out = sched.step(raw, t, x, eta=0.0, use_clipped_model_output=True)
        x0 = out.pred_original_sample
        # the same step by hand, as SPEC 1.8 writes it
        raw_h, _ = head(h, x_hand, t)
        x0_h = raw_h.clamp(-1.0, 1.0)
        eps = (x_hand - abar[t].sqrt() * x0_h) / (1 - abar[t]).sqrt()
        ap = abar[ts[i + 1]] if i + 1 < len(ts) else torch.tensor(1.0)
        x_hand = ap.sqrt() * x0_h + (1 - ap).sqrt() * eps
        x = out.prev_sample
        assert (x0 - x0_h).abs().max() < 1e-5 and (x - x_hand).abs().max() < 1e-5
    traj = x0 * scale + off
    best = int(torch.argmax(score))
    return traj, score, best


# --------------------------------------------------------------------------------------------
# frames and 1.1 preprocessing (PIL)
# --------------------------------------------------------------------------------------------


def synth_frame(i, W, H):
    """Smooth gradients plus a few flat shapes (PNG-friendly), moving with the frame index."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    u, v = xx / W, yy / H
    ph = 2 * math.pi * i / 40.0
    r = 70 + 90 * v + 25 * np.sin(2 * math.pi * u + ph)
    g = 110 + 70 * u - 30 * v + 15 * np.cos(ph)
    b = 210 - 120 * v + 20 * np.sin(2 * math.pi * v - ph)
    img = Image.fromarray(np.clip(np.stack([r, g, b], -1), 0, 255).round().astype(np.uint8), "RGB")
    d = ImageDraw.Draw(img)
    s = W / 64.0
    d.rectangle([0, int(0.78 * H), W - 1, H - 1], fill=(96, 88, 80))                 # floor
    px = (0.15 + 0.5 * (i % 40) / 40.0) * W                                           # man, black suit
    d.rectangle([int(px), int(0.30 * H), int(px + 7 * s), int(0.85 * H)], fill=(20, 20, 24))
    d.ellipse([int(px + 1 * s), int(0.16 * H), int(px + 6 * s), int(0.30 * H)], fill=(224, 180, 150))
    qx = (0.80 - 0.3 * (i % 40) / 40.0) * W                                           # woman, red shirt
    d.rectangle([int(qx), int(0.36 * H), int(qx + 6 * s), int(0.60 * H)], fill=(200, 30, 40))
    d.rectangle([int(qx), int(0.60 * H), int(qx + 6 * s), int(0.85 * H)], fill=(40, 50, 110))
    d.ellipse([int(qx + 1 * s), int(0.22 * H), int(qx + 5 * s), int(0.36 * H)], fill=(200, 150, 120))
    d.polygon([(int(0.45 * W), int(0.78 * H)), (int(0.55 * W), int(0.55 * H)),
               (int(0.65 * W), int(0.78 * H))], fill=(40, 160, 70))                  # plant
    return img


def preprocess(path, size=224, mean=CLIP_MEAN, std=CLIP_STD):
    img = Image.open(path).convert("RGB")
    w, h = img.size
    if w <= h:
        nw, nh = size, int(size * h / w)
    else:
        nw, nh = int(size * w / h), size
    img = img.resize((nw, nh), Image.BICUBIC)
    top, left = int(round((nh - size) / 2.0)), int(round((nw - size) / 2.0))
    img = img.crop((left, top, left + size, top + size))
    arr = np.asarray(img, dtype=np.float32) / np.float32(255.0)
    arr = (arr - np.asarray(mean, dtype=np.float32)) / np.asarray(std, dtype=np.float32)
    return torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1)))


# --------------------------------------------------------------------------------------------
# 1.3 pooling, 1.5 prompt
# --------------------------------------------------------------------------------------------


def grid_pool(feats, grid):
    Fn, N, C = feats.shape
    side = int(round(math.sqrt(N)))
    x = feats.transpose(1, 2).reshape(Fn, C, side, side)
    k = side // grid
    return F.avg_pool2d(x, kernel_size=k, stride=k).flatten(2).transpose(1, 2).contiguous()


def track_segments(n_hist, instruction):
    segs = [SYSTEM + " USER: <video_special>"]
    for i in range(n_hist):
        segs += ["<image_sep>", ("coarse", i)]
    segs += ["</video_special><image_special>", ("fine", 0), "</image_special>[Track]" + instruction + " ASSISTANT:"]
    return segs


def vqa_segments(n_frames, question):
    segs = [SYSTEM + " USER: <video_special>"]
    for i in range(n_frames):
        segs += ["<image_sep>", ("coarse", i)]
    segs += ["</video_special>\n" + question + " ASSISTANT:"]
    return segs


def text_chunks(segs):
    """Merge adjacent text pieces: a list of str (text chunk) / tuple (visual placeholder)."""
    out = []
    for s in segs:
        if isinstance(s, str) and out and isinstance(out[-1], str):
            out[-1] += s
        else:
            out.append(s)
    return out


def assemble(segs, tok, vis):
    """tok: tokenizers.Tokenizer; vis: {"coarse": (n,4,D), "fine": (1,64,D)} projected tokens.
    Returns token_ids (L,) with -1 at visual positions, the visual rows (L, D) or None per row,
    and the list of text chunks with their ids (for the report / cross-checks)."""
    ids, rows, chunks = [BOS], [None], []
    for s in text_chunks(segs):
        if isinstance(s, str):
            e = tok.encode(s, add_special_tokens=False).ids
            chunks.append((s, e))
            ids += e
            rows += [None] * len(e)
        else:
            kind, i = s
            v = vis[kind][i]
            ids += [-1] * v.shape[0]
            rows += list(v)
    return torch.tensor(ids, dtype=torch.int64), rows, chunks


def sp_encode_chunk(sp, text):
    """The SentencePiece route for the tokenizer.model-only folder: split off the added marker
    tokens, sp.encode each remaining non-empty piece (SentencePiece adds its dummy prefix)."""
    added = json.loads((TOKDIR / "added_tokens.json").read_text())
    pat = "(" + "|".join(re.escape(m) for m in sorted(added, key=len, reverse=True)) + ")"
    ids = []
    for piece in re.split(pat, text):
        if piece == "":
            continue
        ids += [added[piece]] if piece in added else sp.encode(piece)
    return ids


def input_embeds(token_ids, rows, embed):
    out = []
    for t, r in zip(token_ids.tolist(), rows):
        out.append(r if t == -1 else embed[t])
    return torch.stack(out).contiguous()


# --------------------------------------------------------------------------------------------
# a full model bundle
# --------------------------------------------------------------------------------------------


class Bundle:
    def __init__(self, cfg, seed, with_head=True):
        self.cfg = cfg
        C, D = cfg["vision"]["hidden_size"], cfg["llm"]["hidden_size"]
        self.vision = build_vision(cfg["vision"], seed + 1)
        self.proj = build_projector(C, D, seed + 2)
        self.llm = build_llm(cfg["llm"], seed + 3)
        self.head = build_action_head(D, cfg["action_head"], seed + 4) if with_head else None

    def state_dict(self):
        sd = llm_state(self.llm, self.cfg["llm"]["tie_word_embeddings"])
        sd.update({"model.mm_projector." + k: v.detach().clone() for k, v in self.proj.state_dict().items()})
        sd.update({"model.vision_tower." + k: v for k, v in vision_state(self.vision).items()})
        if self.head is not None:
            sd.update({"model.action_head." + k: v.detach().clone() for k, v in self.head.state_dict().items()})
        return sd

    @torch.no_grad()
    def round_weights(self, dtype):
        """Round every weight to dtype and back to f32 (reference maths stays in f32)."""
        # only what is stored (parameters + persistent buffers such as the anchors); never
        # non-persistent buffers like the RoPE inv_freq, which a loader recomputes in f32
        for mod in [self.vision, self.proj, self.llm] + ([self.head] if self.head is not None else []):
            for t in mod.state_dict(keep_vars=True).values():
                if t.is_floating_point():
                    t.data.copy_(t.data.to(dtype).to(torch.float32))

    @torch.no_grad()
    def encode_frames(self, paths):
        pv = torch.stack([preprocess(p) for p in paths])
        feats = self.vision.forward_features(pv)[:, 1:].contiguous()
        return pv, feats


# --------------------------------------------------------------------------------------------
# cases
# --------------------------------------------------------------------------------------------


QUIET = False


def report(name, tensors):
    if QUIET:
        return
    for k, v in tensors.items():
        if v.is_floating_point():
            print(f"    {name:14s} {k:24s} {str(tuple(v.shape)):18s} max|x| = {v.abs().max().item():.4g}")
        else:
            print(f"    {name:14s} {k:24s} {str(tuple(v.shape)):18s} ({v.dtype})")


@torch.no_grad()
def run_track(b, tok, frame_rel, instruction, noise, name, omit=()):
    cfg = b.cfg
    pv, feats = b.encode_frames([FIX / p for p in frame_rel])
    coarse = grid_pool(feats, cfg["pooling"]["coarse_grid"])
    fine = grid_pool(feats[-1:], cfg["pooling"]["fine_grid"])[0]
    hist = list(range(len(frame_rel) - 1))[-cfg["history_frames"]:]
    vis = {"coarse": b.proj(coarse[hist]), "fine": b.proj(fine)[None]}
    ids, rows, chunks = assemble(track_segments(len(hist), instruction), tok, vis)
    emb = input_embeds(ids, rows, b.llm.model.embed_tokens.weight)
    h = b.llm.model(inputs_embeds=emb[None]).last_hidden_state[0, -1].contiguous()
    traj, score, best = run_action(b.head, cfg["action_head"], h, noise)
    srt = torch.sort(score, descending=True).values
    t = {
        "vision.pixel_values": pv, "vision.patch_features": feats, "pool.coarse": coarse,
        "pool.fine": fine, "prompt.token_ids": ids, "llm.input_embeds": emb, "llm.last_hidden": h,
        "action.noise": noise.contiguous(), "action.trajectories": traj.contiguous(),
        "action.scores": score.contiguous(), "action.best": traj[best].contiguous(),
    }
    for k in omit:
        del t[k]
    report(name, t)
    QUIET or print(f"    {name}: L={len(ids)} history={len(hist)} best anchor={best} "
          f"score margin={float(srt[0] - srt[1]):.4f} clipped x0 frac="
          f"{float(((traj - torch.tensor(cfg['action_head']['traj_offset'])) / torch.tensor(cfg['action_head']['traj_scale'])).abs().ge(1 - 1e-6).float().mean()):.3f}")
    assert float(srt[0] - srt[1]) > 1e-3, "best anchor not robust"
    return t, {"history_frames_used": len(hist), "best_anchor": best, "prompt_len": len(ids),
               "text_chunks": [{"text": c, "ids": e} for c, e in chunks]}


@torch.no_grad()
def greedy(llm, emb, max_new, eos):
    """transformers generate (greedy, KV cache) cross-checked by a no-cache argmax loop."""
    out = llm.generate(inputs_embeds=emb[None], attention_mask=torch.ones(1, emb.shape[0], dtype=torch.long),
                       max_new_tokens=max_new, do_sample=False, eos_token_id=eos, pad_token_id=0)[0].tolist()
    if eos in out:
        out = out[:out.index(eos) + 1]
    ids, margins, cur = [], [], emb
    for _ in range(max_new):
        logits = llm(inputs_embeds=cur[None]).logits[0, -1]
        top = torch.topk(logits, 2).values
        nxt = int(torch.argmax(logits))
        ids.append(nxt)
        margins.append(float(top[0] - top[1]))
        if nxt == eos:
            break
        cur = torch.cat([cur, llm.model.embed_tokens.weight[nxt][None]], 0)
    assert ids == out, (ids, out)
    return out, min(margins)


@torch.no_grad()
def run_vqa(b, tok, frame_rel, question, name, max_new):
    cfg = b.cfg
    pv, feats = b.encode_frames([FIX / p for p in frame_rel])
    coarse = grid_pool(feats, cfg["pooling"]["coarse_grid"])
    ids, rows, chunks = assemble(vqa_segments(len(frame_rel), question), tok, {"coarse": b.proj(coarse)})
    emb = input_embeds(ids, rows, b.llm.model.embed_tokens.weight)
    ans, margin = greedy(b.llm, emb, max_new, EOS)
    # pixel values (600 KB per frame) are checked by track_short and the preprocess fixture only
    t = {"vision.patch_features": feats, "pool.coarse": coarse,
         "prompt.token_ids": ids, "llm.input_embeds": emb, "vqa.answer_ids": torch.tensor(ans, dtype=torch.int64)}
    report(name, t)
    text = tok.decode(ans, skip_special_tokens=False)
    QUIET or print(f"    {name}: L={len(ids)} answer ids={ans} text={text!r} min top1-top2 logit margin={margin:.4f}")
    assert len(ans) > 0 and len(set(ans)) > 1, "degenerate answer"
    assert margin > 1e-2, "greedy decode not robust"
    return t, {"answer_ids": ans, "answer_text": text, "prompt_len": len(ids),
               "text_chunks": [{"text": c, "ids": e} for c, e in chunks]}


# --------------------------------------------------------------------------------------------
# writers
# --------------------------------------------------------------------------------------------


def link_shared(d, name):
    """One copy of the Vicuna tokenizer files: checkpoint folders link to TOKDIR's."""
    os.symlink(os.path.relpath(TOKDIR / name, d), d / name)


def fresh_dir(p):
    if p.exists():
        shutil.rmtree(p)
    p.mkdir(parents=True)


def shard_split(sd):
    first = {k: v for k, v in sd.items() if k.startswith("model.embed_tokens") or k.startswith("model.layers.")}
    second = {k: v for k, v in sd.items() if k not in first}
    return first, second


def write_index(path, shards, files, fmt_meta):
    total = sum(v.numel() * v.element_size() for s in shards for v in s.values())
    wm = {k: f for s, f in zip(shards, files) for k in sorted(s)}
    idx = {"metadata": dict(total_size=total, **fmt_meta), "weight_map": dict(sorted(wm.items()))}
    path.write_text(json.dumps(idx, indent=2) + "\n")


def write_json(path, obj):
    path.write_text(json.dumps(obj, indent=2) + "\n")


def save_st(path, tensors):
    save_file({k: v.detach().clone().contiguous() for k, v in tensors.items()}, str(path), metadata={"format": "pt"})


def uninavid_config(cfg):
    l, v = cfg["llm"], cfg["vision"]
    return {
        "_name_or_path": "./model_zoo/vicuna-7b-v1.5",
        "architectures": ["LlavaLlamaAttForCausalLM"],
        "bos_token_id": l["bos_token_id"],
        "compress_type": "grid:2",
        "eos_token_id": l["eos_token_id"],
        "freeze_mm_mlp_adapter": False,
        "hidden_act": "silu",
        "hidden_size": l["hidden_size"],
        "image_aspect_ratio": "pad",
        "image_grid_pinpoints": None,
        "image_processor": "./uninavid/processor/clip-patch14-224",
        "initializer_range": 0.02,
        "intermediate_size": l["intermediate_size"],
        "max_position_embeddings": l["max_position_embeddings"],
        "max_token": 2048,
        "mm_hidden_size": v["hidden_size"],
        "mm_projector_type": "mlp2x_gelu",
        "mm_use_im_patch_token": False,
        "mm_use_im_start_end": False,
        "mm_vision_select_feature": "patch",
        "mm_vision_select_layer": -2,
        "mm_vision_tower": "eva_vit_g.pth",
        "model_type": "llava",
        "num_attention_heads": l["num_attention_heads"],
        "num_hidden_layers": l["num_hidden_layers"],
        "num_key_value_heads": l["num_key_value_heads"],
        "pad_token_id": 0,
        "pretraining_tp": 1,
        "rms_norm_eps": l["rms_norm_eps"],
        "rope_scaling": None,
        "rope_theta": l["rope_theta"],
        "run_type": "eval",
        "tie_word_embeddings": False,
        "torch_dtype": "float16",
        "transformers_version": "4.31.0",
        "tune_mm_mlp_adapter": False,
        "use_cache": True,
        "use_mm_proj": True,
        "vocab_size": l["vocab_size"],
    }


def hf_tokenizer_files(d):
    """tokenizer_config.json / special_tokens_map.json in the shape transformers 4.31 saves for a
    slow LlamaTokenizer.  legacy=true: the fixture's tokenizer.json uses the legacy LLaMA
    normaliser, and SPEC 2 requires tokenizer.model to tokenize exactly like it."""
    def tokd(s):
        return {"__type": "AddedToken", "content": s, "lstrip": False, "normalized": False,
                "rstrip": False, "single_word": False}
    write_json(d / "tokenizer_config.json", {
        "add_bos_token": True, "add_eos_token": False, "bos_token": tokd("<s>"),
        "clean_up_tokenization_spaces": False, "eos_token": tokd("</s>"), "legacy": True,
        "model_max_length": 2048, "pad_token": None, "padding_side": "right", "sp_model_kwargs": {},
        "tokenizer_class": "LlamaTokenizer", "unk_token": tokd("<unk>"),
    })
    def sm(s):
        return {"content": s, "lstrip": False, "normalized": False, "rstrip": False, "single_word": False}
    write_json(d / "special_tokens_map.json", {"bos_token": sm("<s>"), "eos_token": sm("</s>"),
                                               "pad_token": "<unk>", "unk_token": sm("<unk>")})


# --------------------------------------------------------------------------------------------
# reload check: rebuild every model from the files just written and recompute the case
# --------------------------------------------------------------------------------------------


@torch.no_grad()
def load_into(b, sd):
    """Load a flat SPEC-2 state dict (f32) into a Bundle, strictly."""
    sd = {k: v.to(torch.float32) for k, v in sd.items()}
    def part(prefix):
        return {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
    b.vision.load_state_dict(part("model.vision_tower."), strict=True)
    b.proj.load_state_dict(part("model.mm_projector."), strict=True)
    llm = {k: v for k, v in sd.items()
           if not k.startswith(("model.vision_tower.", "model.mm_projector.", "model.action_head."))}
    tie = b.cfg["llm"]["tie_word_embeddings"]
    assert ("lm_head.weight" in llm) != tie
    if tie:
        llm["lm_head.weight"] = llm["model.embed_tokens.weight"]
    b.llm.load_state_dict(llm, strict=True)
    assert (b.llm.lm_head.weight is b.llm.model.embed_tokens.weight) == tie
    if b.head is not None:
        b.head.load_state_dict(part("model.action_head."), strict=True)


def load_sharded(d, index_name, loader):
    idx = json.loads((d / index_name).read_text())
    sd = {}
    for f in sorted(set(idx["weight_map"].values())):
        part = loader(d / f)
        assert set(part) == {k for k, v in idx["weight_map"].items() if v == f}
        sd.update(part)
    return sd


def assert_same(name, a, b):
    assert set(a) == set(b), (name, sorted(set(a) ^ set(b)))
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and torch.equal(a[k], b[k]), (name, k)


def verify_reload(cases):
    global QUIET
    from safetensors.torch import load_file
    QUIET = True
    tok = Tokenizer.from_file(str(TOKDIR / "tokenizer.json"))
    for c in cases:
        d = FIX / c["checkpoint"]
        if c["checkpoint"] == "uninavid":
            hc = json.loads((d / "config.json").read_text())
            cfg = tiny_config(tie=hc["tie_word_embeddings"])
            cfg["vision"]["num_heads"] = 16
            sd = load_sharded(d, "pytorch_model.bin.index.json", lambda p: torch.load(p, weights_only=True))
            eva = torch.load(d / hc["mm_vision_tower"], weights_only=True)
            pre = "model.vision_tower.vision_tower."
            assert_same("eva vs shard copy", eva, {k[len(pre):]: v for k, v in sd.items() if k.startswith(pre)})
            sd = {k: v for k, v in sd.items() if not k.startswith(pre)}
            sd.update({"model.vision_tower." + k: v for k, v in eva.items()})
            b = Bundle(cfg, seed=99, with_head=False)
        else:
            cfg = json.loads((d / "config.json").read_text())
            if (d / "model.safetensors").exists():
                sd = load_file(str(d / "model.safetensors"))
            else:
                sd = load_sharded(d, "model.safetensors.index.json", load_file)
            b = Bundle(cfg, seed=99)
        load_into(b, sd)
        tk = Tokenizer.from_file(str(d / "tokenizer.json")) if (d / "tokenizer.json").exists() else tok
        exp = load_file(str(FIX / c["expected"]))
        if c["kind"] == "track":
            noise = exp["action.noise"]
            got, _ = run_track(b, tk, c["frames"], c["instruction"], noise, c["name"],
                               omit=c.get("omitted", ()))
        else:
            got, _ = run_vqa(b, tk, c["frames"], c["question"], c["name"], c["max_new_tokens"])
        assert_same(c["name"], {k: v.contiguous() for k, v in got.items()}, exp)
        print(f"    reload {c['name']:14s} from {c['checkpoint']}: identical")
    QUIET = False


README = """# Test fixtures

Everything here except `vicuna-tokenizer/` is written by `tools/gen_fixtures.py` (run it by hand with
a Python that has torch, transformers, timm, diffusers, safetensors, tokenizers, sentencepiece,
pillow; it is deterministic).  The script's docstring says which peer library computed each stage.

- `frames/000.png`..`039.png`: synthetic 64x48 RGB frames; `frames/nonsquare.jpg`: 300x200, q85, 4:4:4.
- `ckpt-f32/`: SPEC 2 checkpoint (config.json, f32 model.safetensors, tied embeddings, tokenizer.json).
- `ckpt-bf16-sharded/`: same architecture, other weights, bf16, two safetensors shards + index, untied.
- `uninavid/`: Uni-NaVid / LLaVA-style folder: HF llama fields + `mm_*` keys in config.json, f16
  `pytorch_model-0000N-of-00002.bin` shards + index (vision tower also stored there under
  `model.vision_tower.vision_tower.*`), `eva_vit_g.pth` (LAVIS names, f16; `mm_vision_tower`
  points to it), `tokenizer.model` + `added_tokens.json` + tokenizer_config / special_tokens_map,
  no tokenizer.json.  VQA only; its tiny EVA tower has 16 heads (the EVA ViT-g default).
- `expected/cases.json`: each case (checkpoint, frames, instruction/question, noise, ...);
  `expected/<case>.safetensors`: the SPEC 3 dump tensors of that case (f32, ids i64), less the large
  vision tensors its `omitted` list names (the parity test accepts a missing tensor only if listed);
  `expected/preprocess_nonsquare.safetensors`: PIL pixel values of nonsquare.jpg and 000.png.

Each file is stored once: the checkpoint folders' `tokenizer.json` and `uninavid/tokenizer.model` are
symbolic links into `vicuna-tokenizer/`, whose `tokenizer.json` links to the product's copy in
`weights/vicuna-tokenizer/` (the preset models' tokenizer, embedded in the binary).
"""


# --------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------


def main():
    assert (TOKDIR / "tokenizer.json").exists(), TOKDIR
    print("torch", torch.__version__)
    cases = []

    # ---- frames ------------------------------------------------------------------------
    print("frames/")
    fresh_dir(FIX / "frames")
    frames = []
    for i in range(40):
        rel = f"frames/{i:03d}.png"
        synth_frame(i, 64, 48).save(FIX / rel, optimize=True)
        frames.append(rel)
    synth_frame(7, 300, 200).save(FIX / "frames/nonsquare.jpg", quality=85, subsampling=0)

    fresh_dir(FIX / "expected")
    pre = {"vision.pixel_values": preprocess(FIX / "frames/nonsquare.jpg")[None],
           "png.pixel_values": preprocess(FIX / "frames/000.png")[None]}
    report("preprocess", pre)
    # second peer: transformers' PIL-backed CLIP image processor (the slow processor Uni-NaVid /
    # LLaVA use) must give exactly the same pixels
    import transformers
    clip_cls = getattr(transformers, "CLIPImageProcessorPil", None)
    if clip_cls is not None:
        proc = clip_cls(size={"shortest_edge": 224}, crop_size={"height": 224, "width": 224},
                        do_center_crop=True, resample=Image.BICUBIC, image_mean=CLIP_MEAN, image_std=CLIP_STD)
        for k, f in [("vision.pixel_values", "frames/nonsquare.jpg"), ("png.pixel_values", "frames/000.png")]:
            ref = proc(Image.open(FIX / f).convert("RGB"), return_tensors="pt")["pixel_values"]
            assert torch.equal(ref, pre[k]), (k, (ref - pre[k]).abs().max())
        print("    preprocess: transformers CLIPImageProcessorPil agrees exactly")
    else:
        print("    preprocess: CLIPImageProcessorPil not available, cross-check skipped")
    save_st(FIX / "expected/preprocess_nonsquare.safetensors", pre)

    tok = Tokenizer.from_file(str(TOKDIR / "tokenizer.json"))
    assert tok.get_vocab_size() == 32007

    # ---- ckpt-f32 ----------------------------------------------------------------------
    print("ckpt-f32/")
    cfg = tiny_config(tie=True)
    cfg["action_head"]["camera_height"] = 0.4      # optional key, present here only
    b = Bundle(cfg, seed=1000)
    d = FIX / "ckpt-f32"
    fresh_dir(d)
    write_json(d / "config.json", cfg)
    sd = b.state_dict()
    assert "lm_head.weight" not in sd
    save_st(d / "model.safetensors", sd)
    link_shared(d, "tokenizer.json")

    omit = ["vision.pixel_values"]
    t, info = run_track(b, tok, frames[0:5], "Follow the man in the black suit",
                        torch.zeros(40, 10, 3), "track_short", omit=omit)
    save_st(FIX / "expected/track_short.safetensors", t)
    cases.append(dict(name="track_short", kind="track", checkpoint="ckpt-f32", frames=frames[0:5],
                      instruction="Follow the man in the black suit", noise="zeros",
                      expected="expected/track_short.safetensors", omitted=omit,
                      note="vision.pixel_values left out to keep the fixtures small: frames/000.png's "
                           "are in preprocess_nonsquare.safetensors, and every frame is covered by "
                           "vision.patch_features", **info))

    noise = torch.randn(40, 10, 3, generator=torch.Generator().manual_seed(4242))
    omit = ["vision.pixel_values", "vision.patch_features"]
    t, info = run_track(b, tok, frames[0:34], "Follow the woman in the red shirt", noise, "track_long",
                        omit=omit)
    save_st(FIX / "expected/track_long.safetensors", t)
    cases.append(dict(name="track_long", kind="track", checkpoint="ckpt-f32", frames=frames[0:34],
                      instruction="Follow the woman in the red shirt", noise="file",
                      expected="expected/track_long.safetensors",
                      omitted=omit,
                      note="vision tensors of 34 frames left out to keep the fixtures small; every "
                           "frame is covered by pool.coarse (the pooled patch features) here and the "
                           "vision stage by track_short", **info))

    q = "What color is the shirt of the person on the left?"
    t, info = run_vqa(b, tok, frames[10:13], q, "vqa", cfg["max_new_tokens"])
    save_st(FIX / "expected/vqa.safetensors", t)
    cases.append(dict(name="vqa", kind="vqa", checkpoint="ckpt-f32", frames=frames[10:13], question=q,
                      max_new_tokens=cfg["max_new_tokens"], expected="expected/vqa.safetensors", **info))

    # ---- ckpt-bf16-sharded -------------------------------------------------------------
    print("ckpt-bf16-sharded/")
    cfg = tiny_config(tie=False)
    b = Bundle(cfg, seed=2000)
    b.round_weights(torch.bfloat16)
    d = FIX / "ckpt-bf16-sharded"
    fresh_dir(d)
    write_json(d / "config.json", cfg)
    sd = {k: v.to(torch.bfloat16) for k, v in b.state_dict().items()}
    assert "lm_head.weight" in sd
    s1, s2 = shard_split(sd)
    files = ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"]
    save_st(d / files[0], s1)
    save_st(d / files[1], s2)
    write_index(d / "model.safetensors.index.json", [s1, s2], files, {})
    link_shared(d, "tokenizer.json")

    noise = torch.randn(40, 10, 3, generator=torch.Generator().manual_seed(777))
    omit = ["vision.pixel_values"]
    t, info = run_track(b, tok, frames[20:23], "Follow the man in the black suit", noise, "bf16_track",
                        omit=omit)
    save_st(FIX / "expected/bf16_track.safetensors", t)
    cases.append(dict(name="bf16_track", kind="track", checkpoint="ckpt-bf16-sharded", frames=frames[20:23],
                      instruction="Follow the man in the black suit", noise="file",
                      expected="expected/bf16_track.safetensors", omitted=omit,
                      note="reference computed in f32 from the bf16-rounded weights", **info))

    # ---- uninavid ----------------------------------------------------------------------
    print("uninavid/")
    cfg = tiny_config(tie=False)
    # Neither Uni-NaVid's config.json nor eva_vit_g.pth records the head count; the loader falls
    # back to EVA ViT-g's 16 heads, so the tiny tower here has 16 heads of width 3.
    cfg["vision"]["num_heads"] = 16
    b = Bundle(cfg, seed=3000, with_head=False)
    b.round_weights(torch.float16)
    d = FIX / "uninavid"
    fresh_dir(d)
    write_json(d / "config.json", uninavid_config(cfg))
    sd = b.state_dict()
    hf = {}
    for k, v in sd.items():
        k2 = k.replace("model.vision_tower.", "model.vision_tower.vision_tower.", 1)
        hf[k2] = v.to(torch.float16).clone()
    s1, s2 = shard_split(hf)
    files = ["pytorch_model-00001-of-00002.bin", "pytorch_model-00002-of-00002.bin"]
    torch.save(s1, d / files[0])
    torch.save(s2, d / files[1])
    write_index(d / "pytorch_model.bin.index.json", [s1, s2], files, {})
    eva = {k: v.to(torch.float16).clone() for k, v in vision_state(b.vision).items()}
    torch.save(eva, d / "eva_vit_g.pth")
    link_shared(d, "tokenizer.model")
    shutil.copyfile(TOKDIR / "added_tokens.json", d / "added_tokens.json")
    hf_tokenizer_files(d)
    assert not (d / "tokenizer.json").exists()

    q = "What is the man in the black suit doing?"
    t, info = run_vqa(b, tok, frames[30:33], q, "uninavid_vqa", 8)
    # the folder has only tokenizer.model: re-derive every text chunk with sentencepiece
    sp = spm.SentencePieceProcessor(model_file=str(d / "tokenizer.model"))
    for c in info["text_chunks"]:
        assert sp_encode_chunk(sp, c["text"]) == c["ids"], c
    print("    uninavid_vqa: sentencepiece agrees with tokenizer.json on every chunk")
    save_st(FIX / "expected/uninavid_vqa.safetensors", t)
    cases.append(dict(name="uninavid_vqa", kind="vqa", checkpoint="uninavid", frames=frames[30:33], question=q,
                      max_new_tokens=8, expected="expected/uninavid_vqa.safetensors",
                      note="reference computed in f32 from the f16-rounded weights; the vision tower "
                           "has 16 heads (EVA ViT-g default, not recorded in the folder); "
                           "max_new_tokens is not in the folder's config", **info))

    write_json(FIX / "expected/cases.json", {
        "generator": "tools/gen_fixtures.py",
        "paths": "relative to tests/fixtures/",
        "conventions": {
            "noise": "zeros = action.noise is all zeros; file = seeded torch noise, read action.noise from the expected file",
            "action.scores": "raw score_head logits of the last DDIM pass",
            "action.trajectories": "denormalised last x0 (after clipping to [-1,1]), metres / radians",
            "prompt.token_ids": "i64, BOS first, -1 at visual positions",
            "text_chunks": "each text chunk between visual placeholders and its ids from tokenizer.json encode(chunk, add_special_tokens=False)",
        },
        "preprocess": {"expected": "expected/preprocess_nonsquare.safetensors",
                       "vision.pixel_values": "frames/nonsquare.jpg", "png.pixel_values": "frames/000.png"},
        "cases": cases,
    })
    (FIX / "README.md").write_text(README)
    print("reload check")
    verify_reload(cases)
    print("done")


if __name__ == "__main__":
    sys.exit(main())
