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

/// tanh-approximated GELU (candle's `gelu`); fused with its backward when tracked.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if tracked(&[x]) && fused::eligible(x) {
        Ok(fused::gelu(x)?)
    } else {
        Ok(x.gelu()?)
    }
}

/// `x Wᵀ + b` over the last dimension. With gradients tracked the leading
/// dimensions are flattened into rows and the bias enters as `1 bᵀ`, so that
/// candle's backward finds the weight and bias gradients by one gemm each:
/// its gradient of a broadcast operand is a strided single-thread reduction
/// over the broadcast dimensions (a quarter of the action head's training
/// step). Inference runs the layer's own forward (candle's, or the packed
/// bf16 kernel's).
pub fn linear(l: &super::linear::Linear, x: &Tensor) -> Result<Tensor> {
    let Some(l) = l.as_dense() else {
        return Ok(l.forward(x)?);
    };
    let w = l.weight();
    let b = l.bias();
    if !tracked(&[x, w]) && !b.is_some_and(|b| b.track_op()) {
        return Ok(l.forward(x)?);
    }
    let mut dims = x.dims().to_vec();
    let din = x.dim(D::Minus1)?;
    let rows = x.elem_count() / din.max(1);
    let y = x.reshape((rows, din))?.matmul(&w.t()?)?;
    let y = match b {
        Some(b) => (y + ones_rows(rows, b)?)?,
        None => y,
    };
    if let Some(last) = dims.last_mut() {
        *last = w.dim(0)?;
    }
    Ok(y.reshape(dims)?)
}

/// `v` `(D)` repeated over `rows` rows as a product `1 vᵀ` `(rows, D)`: its
/// gradient with respect to `v` is a gemm, not a reduction.
fn ones_rows(rows: usize, v: &Tensor) -> Result<Tensor> {
    let ones = Tensor::ones((rows, 1), v.dtype(), v.device())?;
    Ok(ones.matmul(&v.unsqueeze(0)?)?)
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
        Ok(Self::from_weights(weight, bias, eps))
    }

    pub fn from_weights(weight: Tensor, bias: Tensor, eps: f64) -> Self {
        Self {
            inner: candle_nn::LayerNorm::new(weight.clone(), bias.clone(), eps),
            weight,
            bias,
            eps,
        }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if tracked(&[x, &self.weight, &self.bias]) {
            // candle's layer_norm_slow, with the affine part as in [`linear`].
            let dims = x.dims().to_vec();
            let d = x.dim(D::Minus1)?;
            let rows = x.elem_count() / d.max(1);
            let dtype = x.dtype();
            // Statistics in f32 for half-precision input, as candle's.
            let x = match dtype {
                candle_core::DType::F16 | candle_core::DType::BF16 => {
                    x.to_dtype(candle_core::DType::F32)?
                }
                _ => x.clone(),
            };
            let x = x.reshape((rows, d))?;
            let xc = x.broadcast_sub(&x.mean_keepdim(1)?)?;
            let var = xc.sqr()?.mean_keepdim(1)?;
            let xhat = xc
                .broadcast_div(&(var + self.eps)?.sqrt()?)?
                .to_dtype(dtype)?;
            let y = ((xhat * ones_rows(rows, &self.weight)?)? + ones_rows(rows, &self.bias)?)?;
            Ok(y.reshape(dims)?)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::tests::{max_diff, randn};
    use candle_core::{DType, Var};

    /// `a` and `b` agree within `tol`, and so do the gradients of a weighted
    /// sum of each with respect to every variable in `vars`.
    fn assert_same(a: &Tensor, b: &Tensor, vars: &[&Var], tol: f32) {
        assert!(max_diff(a, b) < tol, "values differ by {}", max_diff(a, b));
        let w = randn(a.dims(), 99);
        let ga = (a * w.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gb = (b * w.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in vars {
            let (x, y) = (
                ga.get(v.as_tensor()).unwrap(),
                gb.get(v.as_tensor()).unwrap(),
            );
            assert!(
                max_diff(x, y) < tol,
                "gradients differ by {}",
                max_diff(x, y)
            );
        }
    }

    #[test]
    fn the_tracked_linear_is_candles_linear_with_its_gradients() {
        let x = randn(&[4, 6, 5], 1);
        let w = randn(&[3, 5], 2);
        let b = randn(&[3], 3);
        for bias in [Some(b.as_tensor().clone()), None] {
            let l = candle_nn::Linear::new(w.as_tensor().clone(), bias.clone());
            let ours = linear(
                &super::super::linear::Linear::Dense(l.clone()),
                x.as_tensor(),
            )
            .unwrap();
            assert_eq!(ours.dims(), &[4, 6, 3]);
            let theirs = l.forward(x.as_tensor()).unwrap();
            let vars: Vec<&Var> = if bias.is_some() {
                vec![&x, &w, &b]
            } else {
                vec![&x, &w]
            };
            assert_same(&ours, &theirs, &vars, 1e-5);
        }
        // Untracked input and weights take candle's path unchanged.
        let l = candle_nn::Linear::new(w.as_tensor().detach(), Some(b.as_tensor().detach()));
        let xd = x.as_tensor().detach();
        assert_eq!(
            max_diff(
                &linear(&super::super::linear::Linear::Dense(l.clone()), &xd).unwrap(),
                &l.forward(&xd).unwrap()
            ),
            0.0
        );
    }

    #[test]
    fn the_tracked_layer_norm_is_candles_with_its_gradients() {
        let x = randn(&[3, 4, 16], 4);
        let w = randn(&[16], 5);
        let b = randn(&[16], 6);
        let ln = LayerNorm::from_weights(w.as_tensor().clone(), b.as_tensor().clone(), 1e-6);
        let ours = ln.forward(x.as_tensor()).unwrap();
        let theirs =
            candle_nn::ops::layer_norm_slow(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-6)
                .unwrap();
        assert_same(&ours, &theirs, &[&x, &w, &b], 1e-5);
        // And the inference kernel's value.
        let fast = ln.inner.forward(&x.as_tensor().detach()).unwrap();
        assert!(max_diff(&ours.detach(), &fast) < 1e-5);
        assert_eq!(ours.dtype(), DType::F32);
    }

    /// Half-precision input (the CUDA training path) keeps its dtype and
    /// matches the f32 path on the same rounded values, gradients included.
    #[test]
    fn the_tracked_layer_norm_takes_half_precision_input() {
        let half =
            |v: &Var| Var::from_tensor(&v.as_tensor().to_dtype(DType::F16).unwrap()).unwrap();
        let wide =
            |v: &Var| Var::from_tensor(&v.as_tensor().to_dtype(DType::F32).unwrap()).unwrap();
        let (x16, w16, b16) = (
            half(&randn(&[3, 4, 16], 7)),
            half(&randn(&[16], 8)),
            half(&randn(&[16], 9)),
        );
        let (x32, w32, b32) = (wide(&x16), wide(&w16), wide(&b16));
        let ours = LayerNorm::from_weights(w16.as_tensor().clone(), b16.as_tensor().clone(), 1e-6)
            .forward(x16.as_tensor())
            .unwrap();
        assert_eq!(ours.dtype(), DType::F16);
        let reference =
            LayerNorm::from_weights(w32.as_tensor().clone(), b32.as_tensor().clone(), 1e-6)
                .forward(x32.as_tensor())
                .unwrap();
        let as32 = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        // f16 keeps 11 significant bits: values of a few units to ≈ 1e-2.
        assert!(max_diff(&as32(&ours), &reference) < 2e-2);
        let w = randn(ours.dims(), 10);
        let g16 = (as32(&ours) * w.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g32 = (&reference * w.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (a, b) in [(&x16, &x32), (&w16, &w32), (&b16, &b32)] {
            let (ga, gb) = (
                g16.get(a.as_tensor()).unwrap(),
                g32.get(b.as_tensor()).unwrap(),
            );
            assert_eq!(ga.dtype(), DType::F16);
            let scale = max_diff(gb, &gb.zeros_like().unwrap());
            let d = max_diff(&as32(ga), gb);
            assert!(
                d < 2e-2 * scale.max(1.0),
                "gradients differ by {d} (largest {scale})"
            );
        }
    }
}
