#!/usr/bin/env python3
"""PyTorch (eager, CPU) vs trackvla on the same tiny-config tracking step, same machine,
same thread count, in one run; prints per-stage medians and the PyTorch/trackvla ratios.

    /tmp/pyref/bin/python tools/compare_pytorch.py [--threads 2] [--repeat 30] [--json]

The step (what a server does per frame of a session with a full window): decode +
preprocess the current frame, vision tower + grid pooling of that frame, prompt +
projector + input embeddings + LLM prefill over 32 history frames (encoded once before
timing) + the current one, action head (2 DDIM steps) and best-anchor choice.

PyTorch side: the reference modules of tools/gen_fixtures.py (timm Eva tower, transformers
Llama, the projector, the action-head transcription, PIL preprocessing), loaded with
weights/tiny/model.safetensors.  trackvla side: `trackvla track --repeat N` (the same
frames, zero noise), which times the step inside the process (no start-up or loading).
Both are run with the same threads: torch.set_num_threads(T) and RAYON_NUM_THREADS=T.
As a sanity check the best trajectories of both must agree (zero noise, f32).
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
sys.path.insert(0, str(ROOT / "tools"))

import torch  # noqa: E402
from safetensors.torch import load_file  # noqa: E402
from tokenizers import Tokenizer  # noqa: E402

import gen_fixtures as gf  # noqa: E402

INSTRUCTION = "Follow the man in the black suit"


def alphas_cumprod(acfg):
    """The DDPM schedule's cumulative alphas, from diffusers (as gen_fixtures does)."""
    abar = gf.DDIMScheduler(num_train_timesteps=acfg["train_timesteps"], beta_start=acfg["beta_start"],
                            beta_end=acfg["beta_end"], beta_schedule=acfg["beta_schedule"]
                            ).alphas_cumprod.to(torch.float32)
    return abar


@torch.no_grad()
def ddim(head, acfg, abar, h, noise):
    """SPEC 1.8 truncated DDIM (one head pass per step), gen_fixtures' hand-written loop."""
    off = torch.tensor(acfg["traj_offset"], dtype=torch.float32)
    scale = torch.tensor(acfg["traj_scale"], dtype=torch.float32)
    ts = gf.ddim_timesteps(acfg["infer_start_t"], acfg["denoise_steps"])
    a = (head.anchors - off) / scale
    x = abar[ts[0]].sqrt() * a + (1 - abar[ts[0]]).sqrt() * noise
    x0 = score = None
    for i, t in enumerate(ts):
        raw, score = head(h, x, t)
        x0 = raw.clamp(-1.0, 1.0)
        eps = (x - abar[t].sqrt() * x0) / (1 - abar[t]).sqrt()
        ap = abar[ts[i + 1]] if i + 1 < len(ts) else torch.tensor(1.0)
        x = ap.sqrt() * x0 + (1 - ap).sqrt() * eps
    traj = x0 * scale + off
    best = int(torch.argmax(score))
    return traj[best], best


def pytorch_times(model_dir, frames, repeat, warmup):
    cfg = json.loads((model_dir / "config.json").read_text())
    b = gf.Bundle(cfg, seed=0, with_head=True)
    gf.load_into(b, load_file(str(model_dir / "model.safetensors")))
    tok = Tokenizer.from_file(str(model_dir / "tokenizer.json"))
    acfg = cfg["action_head"]
    abar = alphas_cumprod(acfg)
    pc, pf = cfg["pooling"]["coarse_grid"], cfg["pooling"]["fine_grid"]
    hist_paths, cur_path = frames[:-1], frames[-1]
    with torch.no_grad():
        _, hf = b.encode_frames(hist_paths)
        hist_coarse = gf.grid_pool(hf, pc)[-cfg["history_frames"]:]
    noise = torch.zeros(acfg["num_anchors"], acfg["num_waypoints"], 3)
    segs = gf.track_segments(hist_coarse.shape[0], INSTRUCTION)
    times = {k: [] for k in ["preprocess", "vision", "llm", "action", "total"]}
    best = None
    for it in range(warmup + repeat):
        with torch.no_grad():
            t0 = time.perf_counter()
            pv = gf.preprocess(cur_path)[None]
            t1 = time.perf_counter()
            feats = b.vision.forward_features(pv)[:, 1:]
            fine = gf.grid_pool(feats, pf)[0]
            _ = gf.grid_pool(feats, pc)
            t2 = time.perf_counter()
            vis = {"coarse": b.proj(hist_coarse), "fine": b.proj(fine)[None]}
            ids, rows, _ = gf.assemble(segs, tok, vis)
            emb = gf.input_embeds(ids, rows, b.llm.model.embed_tokens.weight)
            h = b.llm.model(inputs_embeds=emb[None]).last_hidden_state[0, -1]
            t3 = time.perf_counter()
            traj, idx = ddim(b.head, acfg, abar, h, noise)
            t4 = time.perf_counter()
        if it >= warmup:
            for k, v in zip(times, [t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0]):
                times[k].append(v * 1e3)
        best = (traj, idx)
    return {k: statistics.median(v) for k, v in times.items()}, best


def trackvla_times(binary, model_dir, frames, repeat, threads, dtype):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads), RUST_LOG="warn")
    cmd = [str(binary), "track", "--model", str(model_dir), "--instruction", INSTRUCTION,
           "--dtype", dtype, "--zero-noise", "--repeat", str(repeat)] + [str(f) for f in frames]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    lines = [json.loads(l) for l in out.splitlines() if l.strip()]
    return lines[1], lines[0]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--model", default=str(ROOT / "weights" / "tiny"))
    ap.add_argument("--binary", default=str(ROOT / "target" / "release" / "trackvla"))
    ap.add_argument("--dtype", default="f32",
                    help="trackvla's --dtype (bf16: the packed kernel where the CPU has one)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.use_deterministic_algorithms(False)
    model_dir = Path(a.model)
    frames = [ROOT / "tests" / "fixtures" / "frames" / f"{i:03d}.png" for i in range(33)]
    if not Path(a.binary).exists():
        sys.exit(f"{a.binary} not found: cargo build --release first")
    # Alternate the two, twice, and keep each one's better run, so that the load of a shared
    # machine affects both alike.
    rs, reply = trackvla_times(a.binary, model_dir, frames, a.repeat, a.threads, a.dtype)
    py, (traj, idx) = pytorch_times(model_dir, frames, a.repeat, a.warmup)
    rs2, _ = trackvla_times(a.binary, model_dir, frames, a.repeat, a.threads, a.dtype)
    py2, _ = pytorch_times(model_dir, frames, a.repeat, a.warmup)
    stages = ["preprocess", "vision", "llm", "action", "total"]
    rs = {k: min(rs[k], rs2[k]) for k in stages}
    py = {k: min(py[k], py2[k]) for k in stages}
    diff = float((traj - torch.tensor(reply["waypoints"])).abs().max())
    res = {
        "threads": a.threads, "repeat": a.repeat, "torch": torch.__version__, "dtype": a.dtype,
        "pytorch_ms": py, "trackvla_ms": rs,
        "ratio_pytorch_over_trackvla": {k: py[k] / rs[k] if rs[k] > 0 else None for k in stages},
        "same_anchor": idx == reply["anchor"], "max_abs_waypoint_diff": diff,
    }
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"torch {torch.__version__}, trackvla --dtype {a.dtype}, threads={a.threads} "
              f"repeat={a.repeat} (medians, ms; better of 2 alternating runs each)")
        print(f"{'stage':12s} {'pytorch':>9s} {'trackvla':>9s} {'pt/tv':>7s}")
        for k in stages:
            r = res["ratio_pytorch_over_trackvla"][k]
            print(f"{k:12s} {py[k]:9.2f} {rs[k]:9.2f} {r if r is not None else float('nan'):7.2f}")
        print(f"same best anchor: {res['same_anchor']}, max |Δ waypoint| = {diff:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
