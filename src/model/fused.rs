//! Fused CPU kernels with a backward pass for training: softmax over the last
//! dimension (with an optional additive attention mask folded in), RMSNorm,
//! and grouped-query attention as one node.
//!
//! candle's own fused kernels have no backward, and their differentiable
//! compositions build 5–8 graph nodes per call, each a full pass over the
//! attention scores forward and two or three more backward (plus the
//! zero-filled gradient buffer candle allocates per node): on the tiny
//! model's training step the softmax composition alone takes most of the time.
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

/// One output row per row of `width` values of the inputs (all as long as
/// the output), chunks of rows in parallel: `f(row index, out row, in rows)`.
fn par_rows<const N: usize>(
    op: &str,
    width: usize,
    ins: [&[f32]; N],
    f: impl Fn(usize, &mut [f32], [&[f32]; N]) + Sync,
) -> candle_core::Result<Vec<f32>> {
    let width = width.max(1);
    let len = ins.first().map_or(0, |x| x.len());
    if ins.iter().any(|x| x.len() != len) || !len.is_multiple_of(width) {
        candle_core::bail!("{op}: shapes differ")
    }
    let rpc = rows_per_chunk(width);
    let mut out = vec![0f32; len];
    out.par_chunks_mut(rpc * width)
        .enumerate()
        .for_each(|(c, o)| {
            for (r, o) in o.chunks_mut(width).enumerate() {
                let s = (c * rpc + r) * width;
                f(c * rpc + r, o, ins.map(|x| &x[s..s + width]));
            }
        });
    Ok(out)
}

/// Whether `t` can take the fused path.
pub fn eligible(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// How an additive mask's rows map onto scores `(B, H, Lq, Lk)`:
/// `Some(true)` for one mask per sequence `(B, 1, Lq, Lk)`, `Some(false)` for
/// one shared by the batch (`(1, 1, Lq, Lk)` or `(Lq, Lk)`), `None` if it
/// does not fit.
fn mask_layout(scores: &[usize], mask: &[usize]) -> Option<bool> {
    let &[b, _, q, k] = scores else { return None };
    match *mask {
        [mb, 1, mq, mk] if (mq, mk) == (q, k) && mb == b => Some(true),
        [1, 1, mq, mk] | [mq, mk] if (mq, mk) == (q, k) => Some(false),
        _ => None,
    }
}

/// Whether `mask` fits [`masked_softmax`]'s scores of shape `scores`.
pub fn mask_fits(scores: &[usize], mask: &Tensor) -> bool {
    mask_layout(scores, mask.dims()).is_some()
}

/// `softmax(x + mask)` over the last dim, the mask (optional, see
/// [`mask_layout`]) getting no gradient.
struct MaskedSoftmax;

/// e^x for x ≤ 0 within a few ulp, 0 below −87.3 (so 0 for −∞, a masked
/// entry), NaN kept; branch-free so that a row loop vectorises (libm's expf,
/// one call per score, costs a tenth of a training step). Cephes' expf: x = n·ln2
/// + r with |r| ≤ ln2/2, a degree-7 polynomial for e^r, 2^n from the bits.
#[inline(always)]
fn exp_nonpos(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // 1.5·2^23: adding it rounds to an integer, whose value sits in the low bits.
    const ROUND: f32 = 12_582_912.0;
    const LO: f32 = -87.3;
    let xc = x.clamp(LO, 0.0);
    let nr = xc * LOG2E + ROUND;
    let n = nr - ROUND;
    let r = xc - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    // n + 127 in [1, 127]: a normal power of two.
    let scale = f32::from_bits(nr.to_bits().wrapping_sub(0x4B40_0000).wrapping_add(127) << 23);
    let y = if x < LO { 0.0 } else { e * scale };
    if x.is_nan() {
        x
    } else {
        y
    }
}

/// Eight running lanes, so that the reduction vectorises (a float sum in
/// order does not).
#[inline(always)]
fn lanes(v: &[f32], init: f32, f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [init; 8];
    let mut it = v.chunks_exact(8);
    for c in &mut it {
        for (a, x) in acc.iter_mut().zip(c) {
            *a = f(*a, *x);
        }
    }
    let r = it.remainder().iter().fold(init, |a, x| f(a, *x));
    acc.iter().fold(r, |a, x| f(a, *x))
}

fn softmax_row(x: &[f32], m: Option<&[f32]>, y: &mut [f32]) {
    match m {
        Some(m) => y
            .iter_mut()
            .zip(x.iter().zip(m))
            .for_each(|(y, (x, m))| *y = x + m),
        None => y.copy_from_slice(x),
    }
    let max = lanes(y, f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        y.iter_mut().for_each(|v| *v = 0.0);
        return;
    }
    y.iter_mut().for_each(|v| *v = exp_nonpos(*v - max));
    let r = 1.0 / lanes(y, 0.0, |a, b| a + b);
    y.iter_mut().for_each(|v| *v *= r);
}

/// Softmax of every row of `x` (shape `dims`), plus the rows of `mask`
/// (`(values, one per sequence)`) for 4-d scores.
fn softmax_rows(
    x: &[f32],
    mask: Option<(&[f32], bool)>,
    dims: &[usize],
) -> candle_core::Result<CpuStorage> {
    let lk = dims.last().copied().unwrap_or(1).max(1);
    let (heads, lq) = match *dims {
        [_, h, q, _] => (h.max(1), q.max(1)),
        _ => (1, 1),
    };
    let y = par_rows("fused-softmax", lk, [x], |row, y, [x]| {
        // Row (b, h, i) of the scores reads row (b, i) of a per-sequence mask, i of a shared one.
        let m = mask.map(|(m, per_seq)| {
            let (b, i) = (row / (heads * lq), row % lq);
            let s = (if per_seq { b * lq + i } else { i }) * lk;
            &m[s..s + lk]
        });
        softmax_row(x, m, y);
    })?;
    Ok(CpuStorage::F32(y))
}

impl CustomOp1 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "fused-softmax"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "fused-softmax")?;
        Ok((softmax_rows(x, None, l.dims())?, l.shape().clone()))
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
        let Some(per_seq) = mask_layout(l1.dims(), l2.dims()) else {
            candle_core::bail!(
                "{op}: mask {:?} does not fit scores {:?}",
                l2.shape(),
                l1.shape()
            )
        };
        Ok((
            softmax_rows(x, Some((m, per_seq)), l1.dims())?,
            l1.shape().clone(),
        ))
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
        let lk = l1.dims().last().copied().unwrap_or(1);
        let dx = par_rows(self.name(), lk, [y, g], |_, o, [y, g]| {
            // Σ y⊙g through the output row, so that the sum vectorises.
            o.iter_mut()
                .zip(y.iter().zip(g))
                .for_each(|(o, (y, g))| *o = y * g);
            let s = lanes(o, 0.0, |a, b| a + b);
            for ((o, y), g) in o.iter_mut().zip(y).zip(g) {
                *o = y * (g - s);
            }
        })?;
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

fn softmax_grad(y: &Tensor, g: &Tensor) -> candle_core::Result<Tensor> {
    y.contiguous()?
        .apply_op2_no_bwd(&g.contiguous()?, &SoftmaxGrad)
}

/// Softmax over the last dim of a contiguous f32 CPU tensor, differentiable.
pub fn softmax_last_dim(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(MaskedSoftmax)
}

/// `softmax(scores + mask)` over the last dim, differentiable in `scores`:
/// `scores` `(B, H, Lq, Lk)`, additive `mask` (−∞ hides) `(B, 1, Lq, Lk)`
/// per sequence or `(1, 1, Lq, Lk)` / `(Lq, Lk)` for all.
pub fn masked_softmax(scores: &Tensor, mask: &Tensor) -> candle_core::Result<Tensor> {
    scores
        .contiguous()?
        .apply_op2(&mask.contiguous()?, MaskedSoftmax)
}

/// The gradients of `a` and `b` from a one-pass backward op that wrote them
/// one after the other.
fn split_grads(
    both: &Tensor,
    a: &Tensor,
    b: &Tensor,
) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
    let both = both.flatten_all()?;
    let n = a.elem_count();
    let ga = both.narrow(0, 0, n)?.reshape(a.shape())?;
    let gb = both.narrow(0, n, b.elem_count())?.reshape(b.shape())?;
    Ok((Some(ga), Some(gb)))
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
        if l1.dims().last() != Some(&w.len()) {
            candle_core::bail!("{}: weight does not fit {:?}", self.name(), l1.shape())
        }
        let y = par_rows(self.name(), w.len(), [x], |_, o, [x]| {
            let r = rms_inv(x, self.eps);
            for ((o, x), w) in o.iter_mut().zip(x).zip(w) {
                *o = x * r * w;
            }
        })?;
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        // One pass: the rows of dx, then dw as one more row.
        let both = x.contiguous()?.apply_op3_no_bwd(
            w,
            &g.contiguous()?,
            &RmsNormGrad { eps: self.eps },
        )?;
        split_grads(&both, x, w)
    }
}

/// With r = 1/rms(x) per row: dx = r·(g⊙w − x·r²·mean(g⊙w⊙x)) and
/// dw = Σ_rows g⊙x·r, returned as `(rows + 1, d)`: dx's rows, then dw.
struct RmsNormGrad {
    eps: f32,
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
        let mut out = vec![0f32; x.len() + d];
        let (dx, dw) = out.split_at_mut(x.len());
        let sum = dx
            .par_chunks_mut(rpc * d)
            .zip(x.par_chunks(rpc * d).zip(g.par_chunks(rpc * d)))
            .map(|(o, (x, g))| {
                let mut acc = vec![0f32; d];
                for ((o, x), g) in o.chunks_mut(d).zip(x.chunks(d)).zip(g.chunks(d)) {
                    let r = rms_inv(x, self.eps);
                    let dot: f32 = x.iter().zip(g).zip(w).map(|((x, g), w)| x * g * w).sum();
                    let c = r * r * dot / d as f32;
                    for ((((o, a), x), g), w) in
                        o.iter_mut().zip(acc.iter_mut()).zip(x).zip(g).zip(w)
                    {
                        *o = r * (g * w - x * c);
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
        dw.copy_from_slice(&sum);
        Ok((CpuStorage::F32(out), Shape::from((x.len() / d + 1, d))))
    }
}

/// RMSNorm with gain `w` over the last dim, differentiable in `x` and `w`.
pub fn rms_norm(x: &Tensor, w: &Tensor, eps: f32) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op2(&w.contiguous()?, RmsNorm { eps })
}

/// σ(g) for any g, through e^(−|g|) ≤ 1.
#[inline(always)]
fn sigmoid(g: f32) -> f32 {
    let z = exp_nonpos(-g.abs());
    let s = 1.0 / (1.0 + z);
    if g >= 0.0 {
        s
    } else {
        z * s
    }
}

/// LLaMA's MLP gate `silu(g) ⊙ u` as one node (candle's composition: a silu
/// node whose backward is eight passes, and a product).
struct SwiGlu;

impl CustomOp2 for SwiGlu {
    fn name(&self) -> &'static str {
        "fused-swiglu"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = f32_slice(s1, l1, self.name())?;
        let u = f32_slice(s2, l2, self.name())?;
        let w = l1.dims().last().copied().unwrap_or(1);
        let y = par_rows(self.name(), w, [g, u], |_, y, [g, u]| {
            for ((y, g), u) in y.iter_mut().zip(g).zip(u) {
                *y = g * sigmoid(*g) * u;
            }
        })?;
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
    fn bwd(
        &self,
        g: &Tensor,
        u: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        // One pass: dg's values, then du's.
        let both =
            g.contiguous()?
                .apply_op3_no_bwd(&u.contiguous()?, &dy.contiguous()?, &SwiGluGrad)?;
        split_grads(&both, g, u)
    }
}

/// With s = σ(g): dg = dy⊙u⊙s⊙(1 + g(1 − s)), du = dy⊙g⊙s, as `(2N,)`.
struct SwiGluGrad;

impl CustomOp3 for SwiGluGrad {
    fn name(&self) -> &'static str {
        "fused-swiglu-grad"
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
        let g = f32_slice(s1, l1, self.name())?;
        let u = f32_slice(s2, l2, self.name())?;
        let dy = f32_slice(s3, l3, self.name())?;
        let n = g.len();
        if u.len() != n || dy.len() != n {
            candle_core::bail!("{}: shapes differ", self.name())
        }
        let mut out = vec![0f32; 2 * n];
        let (dg, du) = out.split_at_mut(n);
        let c = CHUNK_ELEMS;
        dg.par_chunks_mut(c)
            .zip(du.par_chunks_mut(c))
            .zip(g.par_chunks(c).zip(u.par_chunks(c)).zip(dy.par_chunks(c)))
            .for_each(|((dg, du), ((g, u), dy))| {
                for ((((dg, du), g), u), dy) in dg.iter_mut().zip(du).zip(g).zip(u).zip(dy) {
                    let s = sigmoid(*g);
                    *dg = dy * u * s * (1.0 + g * (1.0 - s));
                    *du = dy * g * s;
                }
            });
        Ok((CpuStorage::F32(out), Shape::from(2 * n)))
    }
}

/// `silu(g) ⊙ u` (same shapes), differentiable in both.
pub fn swiglu(g: &Tensor, u: &Tensor) -> candle_core::Result<Tensor> {
    if g.shape() != u.shape() {
        candle_core::bail!("swiglu: gate {:?} and up {:?} differ", g.shape(), u.shape())
    }
    g.contiguous()?.apply_op2(&u.contiguous()?, SwiGlu)
}

/// √(2/π), the tanh approximation's constant (candle's `gelu`).
const SQRT_TWO_OVER_PI: f32 = 0.797_884_6;

/// tanh through e^(−2|z|) ≤ 1 (vectorises; libm's tanhf does not).
#[inline(always)]
fn tanh(z: f32) -> f32 {
    let e = exp_nonpos(-2.0 * z.abs());
    let t = (1.0 - e) / (1.0 + e);
    t.copysign(z)
}

/// tanh-approximated GELU, candle's `gelu` elementwise: its backward in
/// candle is eleven tensor passes (two `powf`, a `tanh`); here one.
struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "fused-gelu"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, self.name())?;
        let w = l.dims().last().copied().unwrap_or(1);
        let y = par_rows(self.name(), w, [x], |_, y, [x]| {
            for (y, &v) in y.iter_mut().zip(x) {
                *y = 0.5 * v * (1.0 + tanh(SQRT_TWO_OVER_PI * v * (1.0 + 0.044715 * v * v)));
            }
        })?;
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
    fn bwd(&self, x: &Tensor, _y: &Tensor, dy: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(
            x.contiguous()?
                .apply_op2_no_bwd(&dy.contiguous()?, &GeluGrad)?,
        ))
    }
}

/// With t = tanh(c(x + 0.044715x³)): dx = dy·(½(1 + t) + ½x(1 − t²)·c(1 + 3·0.044715x²)).
struct GeluGrad;

impl CustomOp2 for GeluGrad {
    fn name(&self) -> &'static str {
        "fused-gelu-grad"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let dy = f32_slice(s2, l2, self.name())?;
        let w = l1.dims().last().copied().unwrap_or(1);
        let dx = par_rows(self.name(), w, [x, dy], |_, dx, [x, dy]| {
            for ((dx, &v), &g) in dx.iter_mut().zip(x).zip(dy) {
                let t = tanh(SQRT_TWO_OVER_PI * v * (1.0 + 0.044715 * v * v));
                let du = SQRT_TWO_OVER_PI * (1.0 + 3.0 * 0.044715 * v * v);
                *dx = g * (0.5 * (1.0 + t) + 0.5 * v * (1.0 - t * t) * du);
            }
        })?;
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// tanh-approximated GELU (candle's `gelu`), differentiable.
pub fn gelu(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(Gelu)
}

/// Grouped attention `softmax(q kᵀ + mask) v` as one graph node, with the
/// probabilities kept for the backward: candle's graph would hold four
/// score-sized nodes per layer (two matmul outputs, the softmax, a reshape),
/// each with a zero-filled gradient buffer and an add in the backward pass.
struct Attention {
    /// Probabilities `(B, KV, R·L, T)`.
    p: Tensor,
    /// Output `(B, KV, R·L, hd)`.
    out: Tensor,
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "fused-attention"
    }
    fn cpu_fwd(
        &self,
        _q: &CpuStorage,
        _lq: &Layout,
        _k: &CpuStorage,
        _lk: &Layout,
        _v: &CpuStorage,
        _lv: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        // Computed with detached tensors in `attention`; the node only records it.
        let out = self.out.flatten_all()?.to_vec1::<f32>()?;
        Ok((CpuStorage::F32(out), self.out.shape().clone()))
    }
    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _out: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dv = self.p.t()?.matmul(&g)?;
        let dp = g.matmul(&v.t()?)?;
        let ds = softmax_grad(&self.p, &dp)?;
        let dq = ds.matmul(k)?;
        let dk = ds.t()?.matmul(q)?;
        Ok((Some(dq), Some(dk), Some(dv)))
    }
}

/// `softmax(q kᵀ + mask) v` for grouped-query attention, differentiable in
/// `q`, `k` and `v`: `q` `(B, KV, R·L, hd)` (already scaled; the R query heads
/// of each kv head stacked along the rows), `k` / `v` `(B, KV, T, hd)`, `mask`
/// as in [`masked_softmax`] for the scores `(B, KV·R, L, T)`, or none →
/// `(B, KV, R·L, hd)`. f32 on the CPU (see [`eligible`]).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    heads: usize,
) -> candle_core::Result<Tensor> {
    let (b, kv, rl, _) = q.dims4()?;
    let t = k.dim(2)?;
    let l = rl / (heads / kv.max(1)).max(1);
    let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
    let s = q.detach().matmul(&k.detach().t()?)?;
    let p = match mask {
        Some(m) => masked_softmax(&s.reshape((b, heads, l, t))?, m)?,
        None => softmax_last_dim(&s)?,
    }
    .reshape((b, kv, rl, t))?;
    let out = p.matmul(&v.detach())?;
    q.apply_op3(&k, &v, Attention { p, out })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    /// A seeded standard-normal variable (also used by `ops`' tests).
    pub(crate) fn randn(shape: &[usize], seed: u64) -> Var {
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| rand_distr::StandardNormal.sample(&mut rng))
            .collect();
        Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
    }

    pub(crate) fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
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

    /// `fused` and `comp`, functions of `x`, agree within `tol` and their
    /// gradients within `gtol` (absolute); returns the fused gradient.
    fn assert_same(
        x: &Var,
        fused: &Tensor,
        comp: &Tensor,
        tol: f32,
        gtol: f32,
        seed: u64,
    ) -> Tensor {
        assert!(max_diff(fused, comp) < tol);
        let gf = weighted(fused, seed).backward().unwrap();
        let gc = weighted(comp, seed).backward().unwrap();
        let a = gf.get(x.as_tensor()).unwrap().clone();
        let d = max_diff(&a, gc.get(x.as_tensor()).unwrap());
        assert!(d < gtol, "gradient differs by {d}");
        a
    }

    /// `v`'s gradients in two stores agree within `tol` of the largest entry (or 1).
    fn assert_grad_close(
        gf: &candle_core::backprop::GradStore,
        gc: &candle_core::backprop::GradStore,
        v: &Var,
        tol: f32,
    ) {
        let (a, b) = (
            gf.get(v.as_tensor()).unwrap(),
            gc.get(v.as_tensor()).unwrap(),
        );
        let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        let scale = scale.to_scalar::<f32>().unwrap().max(1.0);
        let d = max_diff(a, b);
        assert!(d / scale < tol, "gradient differs by {d}");
    }

    /// A weighted sum so every output element has its own upstream gradient.
    fn weighted(y: &Tensor, seed: u64) -> Tensor {
        let w = randn(y.dims(), seed);
        (y * w.as_tensor()).unwrap().sum_all().unwrap()
    }

    /// Sequence b left-padded by b tokens (the training batches' mask).
    fn causal_pad_mask(b: usize, l: usize) -> Tensor {
        let pads: Vec<usize> = (0..b).collect();
        crate::model::llama::left_padded_mask(&pads, l, &Device::Cpu).unwrap()
    }

    #[test]
    fn masked_softmax_and_its_gradient_match_the_composition() {
        let x = randn(&[3, 2, 7, 7], 1);
        let mask = causal_pad_mask(3, 7);
        let fused = masked_softmax(x.as_tensor(), &mask).unwrap();
        let comp = candle_nn::ops::softmax(&x.as_tensor().broadcast_add(&mask).unwrap(), D::Minus1)
            .unwrap();
        let a = assert_same(&x, &fused, &comp, 1e-6, 1e-5, 9);
        // Masked entries get neither probability nor gradient.
        let masked = mask
            .eq(f32::NEG_INFINITY)
            .unwrap()
            .broadcast_as(a.dims())
            .unwrap();
        let leak = masked.where_cond(&a, &a.zeros_like().unwrap()).unwrap();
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
    fn a_mask_shared_by_the_batch_matches_the_composition() {
        let x = randn(&[2, 3, 6, 6], 7);
        let causal = causal_pad_mask(1, 6);
        for mask in [causal.clone(), causal.reshape((6, 6)).unwrap()] {
            assert!(mask_fits(x.dims(), &mask));
            let fused = masked_softmax(x.as_tensor(), &mask).unwrap();
            let comp =
                candle_nn::ops::softmax(&x.as_tensor().broadcast_add(&mask).unwrap(), D::Minus1)
                    .unwrap();
            assert_same(&x, &fused, &comp, 1e-6, 1e-5, 3);
        }
    }

    #[test]
    fn the_vectorised_exp_matches_libm() {
        let mut worst = 0f64;
        for i in 0..=100_000 {
            let x = -87.0 * i as f32 / 100_000.0;
            let want = (x as f64).exp();
            let got = exp_nonpos(x) as f64;
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 5e-7, "relative error {worst}");
        assert_eq!(exp_nonpos(0.0), 1.0);
        assert_eq!(exp_nonpos(-100.0), 0.0);
        assert_eq!(exp_nonpos(f32::NEG_INFINITY), 0.0);
        assert!(exp_nonpos(f32::NAN).is_nan());
        // The lanes see every element, remainder included.
        let v: Vec<f32> = (0..19).map(|i| i as f32).collect();
        assert_eq!(lanes(&v, 0.0, |a, b| a + b), 171.0);
        assert_eq!(lanes(&v, f32::NEG_INFINITY, f32::max), 18.0);
    }

    #[test]
    fn swiglu_and_its_gradients_match_the_composition() {
        let g = randn(&[3, 5, 40], 21);
        let u = randn(&[3, 5, 40], 22);
        let g10 = (g.as_tensor() * 10.0).unwrap(); // the tails of σ too
        let fused = swiglu(&g10, u.as_tensor()).unwrap();
        let comp = (candle_nn::ops::silu(&g10).unwrap() * u.as_tensor()).unwrap();
        assert!(max_diff(&fused, &comp) < 1e-4);
        let gf = weighted(&fused, 23).backward().unwrap();
        let gc = weighted(&comp, 23).backward().unwrap();
        for x in [&g, &u] {
            assert_grad_close(&gf, &gc, x, 1e-5);
        }
        assert!(swiglu(g.as_tensor(), &u.as_tensor().narrow(2, 0, 8).unwrap()).is_err());
    }

    #[test]
    fn gelu_and_its_gradient_match_candles() {
        let x = randn(&[3, 7, 50], 31);
        let x4 = (x.as_tensor() * 4.0).unwrap(); // into both tails
        let fused = gelu(&x4).unwrap();
        let comp = x4.gelu().unwrap();
        assert!(max_diff(&fused, &comp) < 1e-6);
        let gf = weighted(&fused, 32).backward().unwrap();
        let gc = weighted(&comp, 32).backward().unwrap();
        assert_grad_close(&gf, &gc, &x, 1e-5);
    }

    #[test]
    fn attention_and_its_gradients_match_the_composition() {
        // 3 sequences, 2 kv heads of 2 query heads each, 6 tokens, head size 4.
        let (b, kv, r, l, hd) = (3, 2, 2, 6, 4);
        let q = randn(&[b, kv, r * l, hd], 11);
        let k = randn(&[b, kv, l, hd], 12);
        let v = randn(&[b, kv, l, hd], 13);
        let mask = causal_pad_mask(b, l);
        for m in [Some(&mask), None] {
            let fused = attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), m, kv * r).unwrap();
            let s = q
                .as_tensor()
                .matmul(&k.as_tensor().t().unwrap())
                .unwrap()
                .reshape((b, kv * r, l, l))
                .unwrap();
            let s = match m {
                Some(m) => s.broadcast_add(m).unwrap(),
                None => s,
            };
            let p = candle_nn::ops::softmax(&s, D::Minus1).unwrap();
            let comp = p
                .reshape((b, kv, r * l, l))
                .unwrap()
                .matmul(v.as_tensor())
                .unwrap();
            assert!(max_diff(&fused, &comp) < 1e-5);
            let gf = weighted(&fused, 14).backward().unwrap();
            let gc = weighted(&comp, 14).backward().unwrap();
            for x in [&q, &k, &v] {
                let d = max_diff(
                    gf.get(x.as_tensor()).unwrap(),
                    gc.get(x.as_tensor()).unwrap(),
                );
                assert!(d < 1e-4, "gradient differs by {d}");
            }
        }
    }

    #[test]
    fn softmax_and_its_gradient_match_the_composition() {
        let x = randn(&[5, 33], 2);
        let fused = softmax_last_dim(x.as_tensor()).unwrap();
        let comp = candle_nn::ops::softmax(x.as_tensor(), D::Minus1).unwrap();
        assert_same(&x, &fused, &comp, 1e-6, 1e-5, 4);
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
            assert_grad_close(&gf, &gc, v, 1e-4);
        }
    }

    #[test]
    fn wrong_mask_shape_is_an_error_not_a_panic() {
        let x = randn(&[2, 2, 4, 4], 1);
        for bad in [causal_pad_mask(3, 4), causal_pad_mask(2, 3)] {
            assert!(masked_softmax(x.as_tensor(), &bad).is_err());
            assert!(!mask_fits(x.dims(), &bad));
        }
        let w = randn(&[3], 1);
        assert!(rms_norm(x.as_tensor(), w.as_tensor(), 1e-5).is_err());
    }
}
