//! Fused CPU kernels with a backward pass for training: softmax over the last
//! dimension (with an optional additive attention mask folded in) and RMSNorm.
//!
//! candle's own fused kernels have no backward, and their differentiable
//! compositions build 5–8 graph nodes per call, each a full pass over the
//! attention scores forward and two or three more backward (plus the
//! zero-filled gradient buffer candle allocates per node): on the tiny
//! model's training step the softmax composition alone was most of the time.
//! These ops are one node each, forward and backward in one pass per row.
//! f32 and contiguous rows on the CPU only; the callers fall back to the
//! compositions otherwise (so CUDA training keeps working).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

/// Rows per rayon task: large enough that scheduling is noise.
const CHUNK_ELEMS: usize = 1 << 14;

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{op}: f32 only")
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{op}: contiguous input only"),
    }
}

fn rows_per_chunk(width: usize) -> usize {
    (CHUNK_ELEMS / width.max(1)).max(1)
}

/// Whether `t` can take the fused path.
pub fn eligible(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// `softmax(x + mask)` over the last dim; `mask` (optional) is `(B, 1, Lq, Lk)`
/// for `x` `(B, H, Lq, Lk)`, or absent. The mask gets no gradient.
struct MaskedSoftmax {
    heads: usize,
    lq: usize,
}

fn softmax_row(x: &[f32], m: Option<&[f32]>, y: &mut [f32]) {
    let mut max = f32::NEG_INFINITY;
    for (j, v) in x.iter().enumerate() {
        let s = v + m.map_or(0.0, |m| m[j]);
        y[j] = s;
        max = max.max(s);
    }
    if max == f32::NEG_INFINITY {
        y.iter_mut().for_each(|v| *v = 0.0);
        return;
    }
    let mut sum = 0f32;
    for v in y.iter_mut() {
        // Masked (−∞) entries: no exp (half of a causal mask).
        *v = if *v == f32::NEG_INFINITY {
            0.0
        } else {
            (*v - max).exp()
        };
        sum += *v;
    }
    let r = 1.0 / sum;
    y.iter_mut().for_each(|v| *v *= r);
}

impl MaskedSoftmax {
    fn run(&self, x: &[f32], mask: Option<&[f32]>, shape: &Shape) -> CpuStorage {
        let lk = shape.dims().last().copied().unwrap_or(1).max(1);
        let mut out = vec![0f32; x.len()];
        let rpc = rows_per_chunk(lk);
        let (heads, lq) = (self.heads.max(1), self.lq.max(1));
        out.par_chunks_mut(rpc * lk)
            .zip(x.par_chunks(rpc * lk))
            .enumerate()
            .for_each(|(c, (yo, xi))| {
                for (r, (y, x)) in yo.chunks_mut(lk).zip(xi.chunks(lk)).enumerate() {
                    let row = c * rpc + r;
                    // Row (b, h, i) of x reads row (b, i) of the mask.
                    let m = mask.map(|m| {
                        let (b, i) = (row / (heads * lq), row % lq);
                        let s = (b * lq + i) * lk;
                        &m[s..s + lk]
                    });
                    softmax_row(x, m, y);
                }
            });
        CpuStorage::F32(out)
    }
}

impl CustomOp1 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "fused-softmax"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "fused-softmax")?;
        Ok((self.run(x, None, l.shape()), l.shape().clone()))
    }
    fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(softmax_grad(y, g)?))
    }
}

impl CustomOp2 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "fused-masked-softmax"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = "fused-masked-softmax";
        let x = f32_slice(s1, l1, op)?;
        let m = f32_slice(s2, l2, op)?;
        let d = l1.shape().dims();
        if d.len() != 4 || l2.shape().dims() != [d[0], 1, d[2], d[3]] {
            candle_core::bail!(
                "{op}: mask {:?} does not fit scores {:?}",
                l2.shape(),
                l1.shape()
            )
        }
        Ok((self.run(x, Some(m), l1.shape()), l1.shape().clone()))
    }
    fn bwd(
        &self,
        _x: &Tensor,
        _mask: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(softmax_grad(y, g)?), None))
    }
}

/// dx = y ⊙ (g − Σ g⊙y) per row, for y = softmax(x).
struct SoftmaxGrad;

impl CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "fused-softmax-grad"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let y = f32_slice(s1, l1, self.name())?;
        let g = f32_slice(s2, l2, self.name())?;
        if y.len() != g.len() {
            candle_core::bail!("{}: shapes differ", self.name())
        }
        let lk = l1.shape().dims().last().copied().unwrap_or(1).max(1);
        let rpc = rows_per_chunk(lk);
        let mut out = vec![0f32; y.len()];
        out.par_chunks_mut(rpc * lk)
            .zip(y.par_chunks(rpc * lk).zip(g.par_chunks(rpc * lk)))
            .for_each(|(o, (y, g))| {
                for ((o, y), g) in o.chunks_mut(lk).zip(y.chunks(lk)).zip(g.chunks(lk)) {
                    let s: f32 = y.iter().zip(g).map(|(a, b)| a * b).sum();
                    for ((o, y), g) in o.iter_mut().zip(y).zip(g) {
                        *o = y * (g - s);
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

fn softmax_grad(y: &Tensor, g: &Tensor) -> candle_core::Result<Tensor> {
    y.contiguous()?
        .apply_op2_no_bwd(&g.contiguous()?, &SoftmaxGrad)
}

/// Softmax over the last dim of a contiguous f32 CPU tensor, differentiable.
pub fn softmax_last_dim(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(MaskedSoftmax { heads: 1, lq: 1 })
}

/// `softmax(scores + mask)` over the last dim, differentiable in `scores`:
/// `scores` `(B, H, Lq, Lk)`, `mask` `(B, 1, Lq, Lk)` (additive, −∞ hides).
pub fn masked_softmax(scores: &Tensor, mask: &Tensor) -> candle_core::Result<Tensor> {
    let (_, h, lq, _) = scores.dims4()?;
    scores
        .contiguous()?
        .apply_op2(&mask.contiguous()?, MaskedSoftmax { heads: h, lq })
}

/// y = x / sqrt(mean(x²) + eps) ⊙ w over the last dim.
struct RmsNorm {
    eps: f32,
}

fn rms_inv(x: &[f32], eps: f32) -> f32 {
    let ms = x.iter().map(|v| v * v).sum::<f32>() / x.len().max(1) as f32;
    1.0 / (ms + eps).sqrt()
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "fused-rms-norm"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let w = f32_slice(s2, l2, self.name())?;
        let d = w.len().max(1);
        if l1.shape().dims().last() != Some(&w.len()) {
            candle_core::bail!("{}: weight does not fit {:?}", self.name(), l1.shape())
        }
        let rpc = rows_per_chunk(d);
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(rpc * d)
            .zip(x.par_chunks(rpc * d))
            .for_each(|(o, x)| {
                for (o, x) in o.chunks_mut(d).zip(x.chunks(d)) {
                    let r = rms_inv(x, self.eps);
                    for ((o, x), w) in o.iter_mut().zip(x).zip(w) {
                        *o = x * r * w;
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (x, g) = (x.contiguous()?, g.contiguous()?);
        let dx = x.apply_op3_no_bwd(
            w,
            &g,
            &RmsNormGrad {
                eps: self.eps,
                wrt_x: true,
            },
        )?;
        let dw = x.apply_op3_no_bwd(
            w,
            &g,
            &RmsNormGrad {
                eps: self.eps,
                wrt_x: false,
            },
        )?;
        Ok((Some(dx), Some(dw)))
    }
}

/// With r = 1/rms(x) per row: dx = r·(g⊙w − x·r²·mean(g⊙w⊙x)), dw = Σ_rows g⊙x·r.
struct RmsNormGrad {
    eps: f32,
    wrt_x: bool,
}

impl CustomOp3 for RmsNormGrad {
    fn name(&self) -> &'static str {
        "fused-rms-norm-grad"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let w = f32_slice(s2, l2, self.name())?;
        let g = f32_slice(s3, l3, self.name())?;
        let d = w.len().max(1);
        if x.len() != g.len() || !x.len().is_multiple_of(d) {
            candle_core::bail!("{}: shapes differ", self.name())
        }
        let rpc = rows_per_chunk(d);
        if self.wrt_x {
            let mut out = vec![0f32; x.len()];
            out.par_chunks_mut(rpc * d)
                .zip(x.par_chunks(rpc * d).zip(g.par_chunks(rpc * d)))
                .for_each(|(o, (x, g))| {
                    for ((o, x), g) in o.chunks_mut(d).zip(x.chunks(d)).zip(g.chunks(d)) {
                        let r = rms_inv(x, self.eps);
                        let dot: f32 = x.iter().zip(g).zip(w).map(|((x, g), w)| x * g * w).sum();
                        let c = r * r * dot / d as f32;
                        for (((o, x), g), w) in o.iter_mut().zip(x).zip(g).zip(w) {
                            *o = r * (g * w - x * c);
                        }
                    }
                });
            Ok((CpuStorage::F32(out), l1.shape().clone()))
        } else {
            let dw = x
                .par_chunks(rpc * d)
                .zip(g.par_chunks(rpc * d))
                .map(|(x, g)| {
                    let mut acc = vec![0f32; d];
                    for (x, g) in x.chunks(d).zip(g.chunks(d)) {
                        let r = rms_inv(x, self.eps);
                        for ((a, x), g) in acc.iter_mut().zip(x).zip(g) {
                            *a += g * x * r;
                        }
                    }
                    acc
                })
                .reduce(
                    || vec![0f32; d],
                    |mut a, b| {
                        a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                        a
                    },
                );
            Ok((CpuStorage::F32(dw), l2.shape().clone()))
        }
    }
}

/// RMSNorm with gain `w` over the last dim, differentiable in `x` and `w`.
pub fn rms_norm(x: &Tensor, w: &Tensor, eps: f32) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op2(&w.contiguous()?, RmsNorm { eps })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    fn randn(shape: &[usize], seed: u64) -> Var {
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| rand_distr::StandardNormal.sample(&mut rng))
            .collect();
        Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// A weighted sum so every output element has its own upstream gradient.
    fn weighted(y: &Tensor, seed: u64) -> Tensor {
        let w = randn(y.dims(), seed);
        (y * w.as_tensor()).unwrap().sum_all().unwrap()
    }

    fn causal_pad_mask(b: usize, l: usize) -> Tensor {
        let mut v = Vec::new();
        for p in 0..b {
            for i in 0..l {
                for j in 0..l {
                    let ok = j <= i && (j >= p || j == i);
                    v.push(if ok { 0f32 } else { f32::NEG_INFINITY });
                }
            }
        }
        Tensor::from_vec(v, (b, 1, l, l), &Device::Cpu).unwrap()
    }

    #[test]
    fn masked_softmax_and_its_gradient_match_the_composition() {
        let x = randn(&[3, 2, 7, 7], 1);
        let mask = causal_pad_mask(3, 7);
        let fused = masked_softmax(x.as_tensor(), &mask).unwrap();
        let comp = candle_nn::ops::softmax(&x.as_tensor().broadcast_add(&mask).unwrap(), D::Minus1)
            .unwrap();
        assert!(max_diff(&fused, &comp) < 1e-6);
        let gf = weighted(&fused, 9).backward().unwrap();
        let gc = weighted(&comp, 9).backward().unwrap();
        let (a, b) = (
            gf.get(x.as_tensor()).unwrap(),
            gc.get(x.as_tensor()).unwrap(),
        );
        assert!(
            max_diff(a, b) < 1e-5,
            "gradient differs by {}",
            max_diff(a, b)
        );
        // Masked entries get neither probability nor gradient.
        let masked = mask
            .eq(f32::NEG_INFINITY)
            .unwrap()
            .broadcast_as(a.dims())
            .unwrap();
        let leak = masked.where_cond(a, &a.zeros_like().unwrap()).unwrap();
        assert_eq!(
            leak.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            0.0
        );
    }

    #[test]
    fn softmax_and_its_gradient_match_the_composition() {
        let x = randn(&[5, 33], 2);
        let fused = softmax_last_dim(x.as_tensor()).unwrap();
        let comp = candle_nn::ops::softmax(x.as_tensor(), D::Minus1).unwrap();
        assert!(max_diff(&fused, &comp) < 1e-6);
        let gf = weighted(&fused, 4).backward().unwrap();
        let gc = weighted(&comp, 4).backward().unwrap();
        let d = max_diff(
            gf.get(x.as_tensor()).unwrap(),
            gc.get(x.as_tensor()).unwrap(),
        );
        assert!(d < 1e-5, "gradient differs by {d}");
    }

    #[test]
    fn rms_norm_and_its_gradients_match_the_composition() {
        // More rows than one rayon chunk, so the weight gradient's reduction is exercised.
        let x = randn(&[4, 300, 64], 3);
        let w = randn(&[64], 5);
        let fused = rms_norm(x.as_tensor(), w.as_tensor(), 1e-5).unwrap();
        let comp = candle_nn::ops::rms_norm_slow(x.as_tensor(), w.as_tensor(), 1e-5).unwrap();
        assert!(max_diff(&fused, &comp) < 1e-5);
        let gf = weighted(&fused, 6).backward().unwrap();
        let gc = weighted(&comp, 6).backward().unwrap();
        for v in [&x, &w] {
            let (a, b) = (
                gf.get(v.as_tensor()).unwrap(),
                gc.get(v.as_tensor()).unwrap(),
            );
            let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
            let scale = scale.to_scalar::<f32>().unwrap().max(1.0);
            assert!(
                max_diff(a, b) / scale < 1e-4,
                "gradient differs by {}",
                max_diff(a, b)
            );
        }
    }

    #[test]
    fn wrong_mask_shape_is_an_error_not_a_panic() {
        let x = randn(&[2, 2, 4, 4], 1);
        let mask = causal_pad_mask(1, 4);
        assert!(masked_softmax(x.as_tensor(), &mask).is_err());
        let w = randn(&[3], 1);
        assert!(rms_norm(x.as_tensor(), w.as_tensor(), 1e-5).is_err());
    }
}
