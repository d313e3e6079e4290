//! EVA ViT vision tower (paper §3, "visual encoder": EVA-CLIP ViT-g), matching
//! LAVIS `eva_vit.py` / timm `Eva` with the final norm removed (SPEC §1.2).
//!
//! Tensor names are LAVIS' (`cls_token`, `pos_embed`, `patch_embed.proj`,
//! `blocks.N.{norm1,attn.qkv,attn.q_bias,attn.v_bias,attn.proj,norm2,mlp.fc1,mlp.fc2}`).

use super::linear::{Activation, Linear};
use candle_core::{Module, Tensor};

use crate::model::ops::{self, LayerNorm};

use crate::config::VisionConfig;
use crate::error::{Error, Result};
use crate::weights::{Init, Vb};

/// Non-overlapping patch embedding; a stride-`p` convolution written as
/// patchify + matmul (identical math, and differentiable without the unused
/// input gradient of conv2d).
struct PatchEmbed {
    /// `(C, 3·p·p)` — the conv kernel `(C, 3, p, p)` flattened.
    weight: Tensor,
    /// `(C)`
    bias: Tensor,
    patch: usize,
}

impl PatchEmbed {
    fn load(vb: Vb, cfg: &VisionConfig) -> Result<Self> {
        let p = cfg.patch_size;
        let c = cfg.hidden_size;
        let weight = vb.get((c, 3, p, p), "weight")?.reshape((c, 3 * p * p))?;
        let bias = vb.get_init(c, "bias", Init::Zeros)?;
        Ok(Self {
            weight,
            bias,
            patch: p,
        })
    }

    /// `(F, 3, S, S)` → `(F, N, C)` in row-major order of the patch grid.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (f, ch, s, _) = x.dims4()?;
        let p = self.patch;
        let g = s / p;
        let patches = x
            .reshape((f, ch, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((f, g * g, ch * p * p))?;
        Ok(patches
            .broadcast_matmul(&self.weight.t()?)?
            .broadcast_add(&self.bias)?)
    }
}

struct Attention {
    /// `qkv.weight (3C, C)`; bias = [q_bias; 0; v_bias] `(3C)`.
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    scale: f64,
}

impl Attention {
    fn load(vb: Vb, cfg: &VisionConfig) -> Result<Self> {
        let c = cfg.hidden_size;
        let w = vb.pp("qkv").get((3 * c, c), "weight")?;
        let q_bias = vb.get_init(c, "q_bias", Init::Zeros)?;
        let v_bias = vb.get_init(c, "v_bias", Init::Zeros)?;
        let k_bias = q_bias.zeros_like()?;
        let bias = Tensor::cat(&[&q_bias, &k_bias, &v_bias], 0)?;
        let head_dim = c / cfg.num_heads;
        Ok(Self {
            qkv: vb.pp("qkv").make_linear(w, Some(bias))?,
            proj: vb.pp("proj").linear(c, c, true)?,
            num_heads: cfg.num_heads,
            scale: (head_dim as f64).powf(-0.5),
        })
    }

    /// `(B, L, C)` → `(B, L, C)`, full (non-causal) attention.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, l, c) = x.dims3()?;
        let h = self.num_heads;
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, l, 3, h, c / h))?
            .permute((2, 0, 3, 1, 4))?;
        let q = (qkv.get(0)?.contiguous()? * self.scale)?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let att = ops::softmax_last_dim(&q.matmul(&k.t()?)?)?;
        let y = att.matmul(&v)?.transpose(1, 2)?.reshape((b, l, c))?;
        Ok(self.proj.forward(&y)?)
    }
}

struct Block {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Block {
    fn load(vb: Vb, cfg: &VisionConfig) -> Result<Self> {
        let c = cfg.hidden_size;
        Ok(Self {
            norm1: LayerNorm::load(vb.pp("norm1"), c, cfg.layer_norm_eps)?,
            attn: Attention::load(vb.pp("attn"), cfg)?,
            norm2: LayerNorm::load(vb.pp("norm2"), c, cfg.layer_norm_eps)?,
            fc1: vb
                .pp("mlp")
                .pp("fc1")
                .linear(c, cfg.intermediate_size, true)?,
            fc2: vb
                .pp("mlp")
                .pp("fc2")
                .linear(cfg.intermediate_size, c, true)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = (x + self.attn.forward(&self.norm1.forward(x)?)?)?;
        let m = self.fc2.forward(
            &self
                .fc1
                .forward_act(&self.norm2.forward(&x)?, Activation::GeluErf)?,
        )?;
        Ok((x + m)?)
    }
}

/// The EVA ViT tower: frames → patch features (CLS dropped, no final norm).
pub struct VisionTower {
    patch_embed: PatchEmbed,
    /// `(1, 1, C)`
    cls_token: Tensor,
    /// `(1, 1+N, C)`
    pos_embed: Tensor,
    blocks: Vec<Block>,
    cfg: VisionConfig,
    span: tracing::Span,
}

impl VisionTower {
    pub fn load(vb: Vb, cfg: &VisionConfig) -> Result<Self> {
        let c = cfg.hidden_size;
        let n = cfg.num_patches();
        let blocks = (0..cfg.num_layers)
            .map(|i| Block::load(vb.pp("blocks").pp(i), cfg))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            patch_embed: PatchEmbed::load(vb.pp("patch_embed").pp("proj"), cfg)?,
            cls_token: vb.get((1, 1, c), "cls_token")?,
            pos_embed: vb.get((1, 1 + n, c), "pos_embed")?,
            blocks,
            cfg: cfg.clone(),
            span: tracing::span!(tracing::Level::TRACE, "vision"),
        })
    }

    /// Pixel values `(F, 3, S, S)` → patch features `(F, N, C)`.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let _enter = self.span.enter();
        let s = self.cfg.image_size;
        match pixels.dims() {
            [_, 3, h, w] if *h == s && *w == s => {}
            d => {
                return Err(Error::Invalid(format!(
                    "vision tower expects (F, 3, {s}, {s}) pixels, got {d:?}"
                )))
            }
        }
        let f = pixels.dim(0)?;
        let x = self
            .patch_embed
            .forward(&pixels.to_dtype(self.cls_token.dtype())?)?;
        let cls = self.cls_token.broadcast_as((f, 1, self.cfg.hidden_size))?;
        let mut x = Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.pos_embed)?;
        for b in &self.blocks {
            x = b.forward(&x)?;
        }
        Ok(x.narrow(1, 1, self.cfg.num_patches())?.contiguous()?)
    }

    /// Output width C.
    pub fn hidden_size(&self) -> usize {
        self.cfg.hidden_size
    }
}
