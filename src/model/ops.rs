//! Normalisation, softmax and rotary ops that pick candle's fused kernels for
//! inference and, when gradients are tracked, our fused CPU kernels with a
//! backward (`fused`: softmax, RMSNorm) or differentiable compositions of
//! basic ops (layer norm, rope, anything off the CPU). candle 0.11's fused
//! `softmax_last_dim`, `layer_norm`, `rms_norm` and `rope` have no backward
//! pass: with them a training step silently stops the gradient. The paths
//! compute the same function (tested).

use candle_core::{Module, Tensor, D};

use super::fused;
use crate::error::Result;
use crate::weights::{Init, Vb};

fn tracked(ts: &[&Tensor]) -> bool {
    ts.iter().any(|t| t.track_op())
}

/// Softmax over the last dimension.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if !tracked(&[x]) {
        Ok(candle_nn::ops::softmax_last_dim(x)?)
    } else if fused::eligible(x) {
        Ok(fused::softmax_last_dim(x)?)
    } else {
        Ok(candle_nn::ops::softmax(x, D::Minus1)?)
    }
}

/// Attention probabilities `softmax(scores + mask)`: `scores` `(B, H, Lq, Lk)`,
/// additive `mask` broadcastable to it (fused when it is `(B, 1, Lq, Lk)`,
/// `(1, 1, Lq, Lk)` or `(Lq, Lk)`).
pub fn masked_softmax(scores: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let fits =
        fused::eligible(scores) && fused::eligible(mask) && fused::mask_fits(scores.dims(), mask);
    if tracked(&[scores]) && fits {
        Ok(fused::masked_softmax(scores, mask)?)
    } else {
        softmax_last_dim(&scores.broadcast_add(mask)?)
    }
}

/// Rotary embedding, rotate-half convention: `x` `(B, H, L, hd)`, cos/sin `(L, hd/2)`.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let x = x.contiguous()?;
    if tracked(&[&x]) {
        Ok(candle_nn::rotary_emb::rope_slow(&x, cos, sin)?)
    } else {
        Ok(candle_nn::rotary_emb::rope(&x, cos, sin)?)
    }
}

/// Rotary embedding, interleaved-pairs convention (llama.cpp / GGUF layout).
pub fn rope_i(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let x = x.contiguous()?;
    if tracked(&[&x]) {
        Ok(candle_nn::rotary_emb::rope_i_slow(&x, cos, sin)?)
    } else {
        Ok(candle_nn::rotary_emb::rope_i(&x, cos, sin)?)
    }
}

/// Affine LayerNorm over the last dimension.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    inner: candle_nn::LayerNorm,
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn load(vb: Vb, dim: usize, eps: f64) -> Result<Self> {
        let weight = vb.get_init(dim, "weight", Init::Ones)?;
        let bias = vb.get_init(dim, "bias", Init::Zeros)?;
        Ok(Self {
            inner: candle_nn::LayerNorm::new(weight.clone(), bias.clone(), eps),
            weight,
            bias,
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if tracked(&[x, &self.weight, &self.bias]) {
            Ok(candle_nn::ops::layer_norm_slow(
                x,
                &self.weight,
                &self.bias,
                self.eps as f32,
            )?)
        } else {
            Ok(self.inner.forward(x)?)
        }
    }
}

/// RMSNorm with a gain over the last dimension (LLaMA).
#[derive(Debug, Clone)]
pub struct RmsNorm {
    inner: candle_nn::RmsNorm,
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn load(vb: Vb, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self::from_weight(
            vb.get_init(dim, "weight", Init::Ones)?,
            eps,
        ))
    }

    pub fn from_weight(weight: Tensor, eps: f64) -> Self {
        Self {
            inner: candle_nn::RmsNorm::new(weight.clone(), eps),
            weight,
            eps,
        }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if tracked(&[x, &self.weight]) && fused::eligible(x) && fused::eligible(&self.weight) {
            Ok(fused::rms_norm(x, &self.weight, self.eps as f32)?)
        } else if tracked(&[x, &self.weight]) {
            Ok(candle_nn::ops::rms_norm_slow(
                x,
                &self.weight,
                self.eps as f32,
            )?)
        } else {
            Ok(self.inner.forward(x)?)
        }
    }
}
