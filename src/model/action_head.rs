//! Anchor-based diffusion action head (paper §3 "Anchor-based Diffusion
//! Action Model", SPEC §1.7): a DiT with in-context conditioning over
//! [cond, timestep, M noised anchors] that predicts a clean trajectory and a
//! score per anchor. Names under `model.action_head.`.

use super::linear::Linear;
use candle_core::{DType, Device, Tensor, D};

use crate::model::ops::{self, LayerNorm};

use crate::config::ActionHeadConfig;
use crate::error::{Error, Result};
use crate::model::diffusion::Schedule;
use crate::weights::Vb;

/// DiT `TimestepEmbedder`: 256-dim sinusoid [cos, sin] → Linear → SiLU → Linear.
struct TimestepEmbedder {
    fc0: Linear,
    fc2: Linear,
}

const FREQ_DIM: usize = 256;

impl TimestepEmbedder {
    fn load(vb: Vb, h: usize) -> Result<Self> {
        Ok(Self {
            fc0: vb.pp("mlp").pp("0").linear(FREQ_DIM, h, true)?,
            fc2: vb.pp("mlp").pp("2").linear(h, h, true)?,
        })
    }

    /// Timesteps `(B)` → `(B, H)`.
    fn forward(&self, ts: &[usize], dtype: DType, device: &Device) -> Result<Tensor> {
        let half = FREQ_DIM / 2;
        let mut v = vec![0f32; FREQ_DIM * ts.len()];
        for (row, &t) in v.chunks_mut(FREQ_DIM).zip(ts) {
            for i in 0..half {
                let freq = (-(10000f64.ln()) * i as f64 / half as f64).exp();
                let arg = t as f64 * freq;
                row[i] = arg.cos() as f32;
                row[half + i] = arg.sin() as f32;
            }
        }
        let e = Tensor::from_vec(v, (ts.len(), FREQ_DIM), device)?.to_dtype(dtype)?;
        ops::linear(
            &self.fc2,
            &candle_nn::ops::silu(&ops::linear(&self.fc0, &e)?)?,
        )
    }
}

struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
}

impl Block {
    fn load(vb: Vb, cfg: &ActionHeadConfig) -> Result<Self> {
        let h = cfg.hidden_size;
        let a = vb.pp("attn");
        let m = vb.pp("mlp");
        Ok(Self {
            norm1: LayerNorm::load(vb.pp("norm1"), h, 1e-6)?,
            qkv: a.pp("qkv").linear(h, 3 * h, true)?,
            proj: a.pp("proj").linear(h, h, true)?,
            norm2: LayerNorm::load(vb.pp("norm2"), h, 1e-6)?,
            fc1: m.pp("fc1").linear(h, 4 * h, true)?,
            fc2: m.pp("fc2").linear(4 * h, h, true)?,
            heads: cfg.num_heads,
        })
    }

    /// `(B, L, H)` → `(B, L, H)`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, l, h) = x.dims3()?;
        let nh = self.heads;
        let hd = h / nh;
        let qkv = ops::linear(&self.qkv, &self.norm1.forward(x)?)?
            .reshape((b, l, 3, nh, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let q = (qkv.get(0)?.contiguous()? * (hd as f64).powf(-0.5))?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let att = ops::softmax_last_dim(&q.matmul(&k.t()?)?)?;
        let y = att.matmul(&v)?.transpose(1, 2)?.reshape((b, l, h))?;
        let x = (x + ops::linear(&self.proj, &y)?)?;
        let m = ops::linear(
            &self.fc2,
            &ops::gelu(&ops::linear(&self.fc1, &self.norm2.forward(&x)?)?)?,
        )?;
        Ok((x + m)?)
    }
}

/// Output of the sampler for a batch of conditions.
#[derive(Debug, Clone)]
pub struct ActionOutput {
    /// `(B, M, Nw, 3)` denormalised trajectories (metres, radians).
    pub trajectories: Tensor,
    /// `(B, M)` logits of the last denoising pass.
    pub scores: Tensor,
    /// Index of the best anchor per batch element.
    pub best: Vec<usize>,
}

pub struct ActionHead {
    cond_proj: Linear,
    t_embedder: TimestepEmbedder,
    x_embedder: Linear,
    blocks: Vec<Block>,
    norm_final: LayerNorm,
    traj_head: Linear,
    score_head: Linear,
    /// `(M, Nw, 3)` un-normalised anchors.
    anchors: Tensor,
    schedule: Schedule,
    cfg: ActionHeadConfig,
    span: tracing::Span,
}

impl ActionHead {
    /// `llm_width` is D, the width of the LLM hidden state that conditions the head.
    pub fn load(vb: Vb, cfg: &ActionHeadConfig, llm_width: usize) -> Result<Self> {
        let h = cfg.hidden_size;
        let nw3 = cfg.num_waypoints * 3;
        let blocks = (0..cfg.num_layers)
            .map(|i| Block::load(vb.pp("blocks").pp(i), cfg))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cond_proj: vb.pp("cond_proj").linear(llm_width, h, true)?,
            t_embedder: TimestepEmbedder::load(vb.pp("t_embedder"), h)?,
            x_embedder: vb.pp("x_embedder").linear(nw3, h, true)?,
            blocks,
            norm_final: LayerNorm::load(vb.pp("norm_final"), h, 1e-6)?,
            traj_head: vb.pp("traj_head").linear(h, nw3, true)?,
            score_head: vb.pp("score_head").linear(h, 1, true)?,
            anchors: vb.get_init(
                (cfg.num_anchors, cfg.num_waypoints, 3),
                "anchors",
                crate::weights::Init::Normal(0.5),
            )?,
            schedule: Schedule::new(cfg),
            cfg: cfg.clone(),
            span: tracing::span!(tracing::Level::TRACE, "action_head"),
        })
    }

    pub fn config(&self) -> &ActionHeadConfig {
        &self.cfg
    }

    pub fn schedule(&self) -> &Schedule {
        &self.schedule
    }

    /// `(M, Nw, 3)` un-normalised anchors.
    pub fn anchors(&self) -> &Tensor {
        &self.anchors
    }

    fn channel_tensor(&self, v: [f32; 3]) -> Result<Tensor> {
        Ok(Tensor::new(&v, self.anchors.device())?.to_dtype(self.anchors.dtype())?)
    }

    /// (x, y, θ) trajectories `(…, 3)` → normalised.
    pub fn normalise(&self, traj: &Tensor) -> Result<Tensor> {
        let off = self.channel_tensor(self.cfg.traj_offset)?;
        let sc = self.channel_tensor(self.cfg.traj_scale)?;
        Ok(traj.broadcast_sub(&off)?.broadcast_div(&sc)?)
    }

    /// Normalised `(…, 3)` → (x, y, θ) in metres and radians.
    pub fn denormalise(&self, x: &Tensor) -> Result<Tensor> {
        let off = self.channel_tensor(self.cfg.traj_offset)?;
        let sc = self.channel_tensor(self.cfg.traj_scale)?;
        Ok(x.broadcast_mul(&sc)?.broadcast_add(&off)?)
    }

    /// One denoiser pass: cond `(B, D)`, noised normalised anchors `(B, M, Nw·3)`,
    /// one timestep per batch element → (x̂₀ `(B, M, Nw·3)` unclipped, score logits `(B, M)`).
    pub fn denoise(&self, cond: &Tensor, x: &Tensor, ts: &[usize]) -> Result<(Tensor, Tensor)> {
        let (b, m, _) = x.dims3()?;
        if ts.len() != b {
            return Err(Error::Invalid(format!(
                "{} timesteps for a batch of {b}",
                ts.len()
            )));
        }
        let dt = self.anchors.dtype();
        let c = ops::linear(&self.cond_proj, &cond.to_dtype(dt)?)?.unsqueeze(1)?;
        let te = self.t_embedder.forward(ts, dt, x.device())?.unsqueeze(1)?;
        let xe = ops::linear(&self.x_embedder, &x.to_dtype(dt)?)?;
        let mut h = Tensor::cat(&[&c, &te, &xe], 1)?;
        for blk in &self.blocks {
            h = blk.forward(&h)?;
        }
        let h = self.norm_final.forward(&h.narrow(1, 2, m)?)?;
        let x0 = ops::linear(&self.traj_head, &h)?;
        let s = ops::linear(&self.score_head, &h)?.squeeze(D::Minus1)?;
        Ok((x0, s))
    }

    /// Truncated DDIM from the anchors (SPEC §1.8). `cond` `(B, D)`, `noise`
    /// `(B, M, Nw, 3)` (zeros for deterministic output).
    pub fn sample(&self, cond: &Tensor, noise: &Tensor) -> Result<ActionOutput> {
        let _enter = self.span.enter();
        let (m, nw) = (self.cfg.num_anchors, self.cfg.num_waypoints);
        let b = cond.dim(0)?;
        if noise.dims() != [b, m, nw, 3] {
            return Err(Error::Invalid(format!(
                "action noise must be ({b}, {m}, {nw}, 3), got {:?}",
                noise.dims()
            )));
        }
        let dt = self.anchors.dtype();
        let a = self
            .normalise(&self.anchors)?
            .reshape((1, m, nw * 3))?
            .broadcast_as((b, m, nw * 3))?;
        let eps = noise.to_dtype(dt)?.reshape((b, m, nw * 3))?;
        let ts = &self.schedule.timesteps;
        let ab0 = self.schedule.alpha_bar(ts.first().copied());
        let mut x = ((a * ab0.sqrt())? + (eps * (1.0 - ab0).sqrt())?)?;
        let mut x0 = x.clone();
        let mut scores = Tensor::zeros((b, m), dt, x.device())?;
        for (i, &t) in ts.iter().enumerate() {
            let (pred, s) = self.denoise(cond, &x, &vec![t; b])?;
            x0 = pred.clamp(-1f32, 1f32)?;
            scores = s;
            let ab_t = self.schedule.alpha_bar(Some(t));
            let ab_p = self.schedule.alpha_bar(ts.get(i + 1).copied());
            let eps_hat = ((&x - (&x0 * ab_t.sqrt())?)? / (1.0 - ab_t).sqrt())?;
            x = ((&x0 * ab_p.sqrt())? + (eps_hat * (1.0 - ab_p).sqrt())?)?;
        }
        let trajectories = self.denormalise(&x0.reshape((b, m, nw, 3))?)?;
        let best = scores
            .to_dtype(DType::F32)?
            .argmax(D::Minus1)?
            .to_vec1::<u32>()?
            .into_iter()
            .map(|i| i as usize)
            .collect();
        Ok(ActionOutput {
            trajectories,
            scores,
            best,
        })
    }
}
