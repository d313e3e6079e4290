//! The fused training kernels (`model::fused`) against the differentiable
//! compositions they replace, forward + backward, side by side in one run, on
//! a quarter of a tracking batch's attention scores (8 sequences × 4 heads ×
//! 276 tokens), its hidden states (8 × 276 × 128) and MLP gates (8 × 276 × 352).
//! The "composed" attention already uses the fused softmax: what is measured
//! is the single graph node.
//!
//! The action head's linear layers, LayerNorm and GELU (32 samples × 42 tokens)
//! against candle's `Linear`, `layer_norm_slow` and `gelu`.
//!
//! `cargo bench --bench train_ops`

use std::time::Duration;

use candle_core::{Device, Tensor, Var, D};
use criterion::{criterion_group, criterion_main, Criterion};
use trackvla::model::{fused, llama, ops};

fn var(shape: &[usize]) -> Var {
    let t = Tensor::randn(0f32, 1.0, shape, &Device::Cpu).expect("randn");
    Var::from_tensor(&t).expect("var")
}

/// The backward pass of `y`, each element weighted by its own upstream gradient.
fn fwd_bwd(y: Tensor, up: &Tensor) {
    let loss = (y * up).expect("mul").sum_all().expect("sum");
    loss.backward().expect("bwd");
}

fn train_ops(c: &mut Criterion) {
    let (b, h, l, d) = (8, 4, 276, 128);
    let mut g = c.benchmark_group("train-ops");
    g.sample_size(10);
    g.warm_up_time(Duration::from_millis(500));
    g.measurement_time(Duration::from_secs(4));
    let x = var(&[b, h, l, l]);
    // Sequence i left-padded by i tokens, as in a training batch.
    let pads: Vec<usize> = (0..b).collect();
    let m = llama::left_padded_mask(&pads, l, &Device::Cpu).expect("mask");
    let up = Tensor::randn(0f32, 1.0, (b, h, l, l), &Device::Cpu).expect("randn");
    let x = x.as_tensor();
    g.bench_function("masked softmax fwd+bwd composed", |bn| {
        bn.iter(|| {
            let s = x.broadcast_add(&m).expect("add");
            fwd_bwd(
                candle_nn::ops::softmax(&s, D::Minus1).expect("softmax"),
                &up,
            )
        })
    });
    g.bench_function("masked softmax fwd+bwd fused", |bn| {
        bn.iter(|| fwd_bwd(fused::masked_softmax(x, &m).expect("softmax"), &up))
    });
    let (hx, w) = (var(&[b, l, d]), var(&[d]));
    let (hx, w) = (hx.as_tensor(), w.as_tensor());
    let uph = Tensor::randn(0f32, 1.0, (b, l, d), &Device::Cpu).expect("randn");
    g.bench_function("rms norm fwd+bwd composed", |bn| {
        bn.iter(|| {
            fwd_bwd(
                candle_nn::ops::rms_norm_slow(hx, w, 1e-5).expect("rms"),
                &uph,
            )
        })
    });
    g.bench_function("rms norm fwd+bwd fused", |bn| {
        bn.iter(|| fwd_bwd(fused::rms_norm(hx, w, 1e-5).expect("rms"), &uph))
    });
    // The grouped attention of one layer: 2 kv heads × 2 query heads, head size 32.
    let (kv, r, hd) = (2, 2, 32);
    let (q, k, v) = (
        var(&[b, kv, r * l, hd]),
        var(&[b, kv, l, hd]),
        var(&[b, kv, l, hd]),
    );
    let (q, k, v) = (q.as_tensor(), k.as_tensor(), v.as_tensor());
    let upa = Tensor::randn(0f32, 1.0, (b, kv, r * l, hd), &Device::Cpu).expect("randn");
    g.bench_function("attention fwd+bwd composed", |bn| {
        bn.iter(|| {
            let s = q.matmul(&k.t().expect("t")).expect("qk");
            let s = s.reshape((b, kv * r, l, l)).expect("reshape");
            let p = fused::masked_softmax(&s, &m).expect("softmax");
            let p = p.reshape((b, kv, r * l, l)).expect("reshape");
            fwd_bwd(p.matmul(v).expect("pv"), &upa)
        })
    });
    g.bench_function("attention fwd+bwd fused", |bn| {
        bn.iter(|| {
            fwd_bwd(
                fused::attention(q, k, v, Some(&m), kv * r).expect("attention"),
                &upa,
            )
        })
    });
    let (gt, ut) = (var(&[b, l, 352]), var(&[b, l, 352]));
    let (gt, ut) = (gt.as_tensor(), ut.as_tensor());
    let upm = Tensor::randn(0f32, 1.0, (b, l, 352), &Device::Cpu).expect("randn");
    g.bench_function("swiglu fwd+bwd composed", |bn| {
        bn.iter(|| {
            fwd_bwd(
                (candle_nn::ops::silu(gt).expect("silu") * ut).expect("mul"),
                &upm,
            )
        })
    });
    g.bench_function("swiglu fwd+bwd fused", |bn| {
        bn.iter(|| fwd_bwd(fused::swiglu(gt, ut).expect("swiglu"), &upm))
    });
    // The action head's shapes: 32 samples × (2 + 40 anchors) tokens × 128, MLP 512.
    let (hb, ht, hd2) = (32, 42, 128);
    let xa = var(&[hb, ht, hd2]);
    let (wa, ba) = (var(&[4 * hd2, hd2]), var(&[4 * hd2]));
    let lin = candle_nn::Linear::new(wa.as_tensor().clone(), Some(ba.as_tensor().clone()));
    let xa = xa.as_tensor();
    let upl = Tensor::randn(0f32, 1.0, (hb, ht, 4 * hd2), &Device::Cpu).expect("randn");
    g.bench_function("head linear+bias fwd+bwd candle", |bn| {
        bn.iter(|| {
            fwd_bwd(
                candle_core::Module::forward(&lin, xa).expect("linear"),
                &upl,
            )
        })
    });
    g.bench_function("head linear+bias fwd+bwd rows", |bn| {
        let lin = trackvla::model::linear::Linear::Dense(lin.clone());
        bn.iter(|| fwd_bwd(ops::linear(&lin, xa).expect("linear"), &upl))
    });
    let (lw, lb) = (var(&[hd2]), var(&[hd2]));
    let ln = ops::LayerNorm::from_weights(lw.as_tensor().clone(), lb.as_tensor().clone(), 1e-6);
    let upn = Tensor::randn(0f32, 1.0, (hb, ht, hd2), &Device::Cpu).expect("randn");
    g.bench_function("head layer norm fwd+bwd candle", |bn| {
        bn.iter(|| {
            fwd_bwd(
                candle_nn::ops::layer_norm_slow(xa, lw.as_tensor(), lb.as_tensor(), 1e-6)
                    .expect("ln"),
                &upn,
            )
        })
    });
    g.bench_function("head layer norm fwd+bwd rows", |bn| {
        bn.iter(|| fwd_bwd(ln.forward(xa).expect("ln"), &upn))
    });
    let xg = var(&[hb, ht, 4 * hd2]);
    let xg = xg.as_tensor();
    g.bench_function("head gelu fwd+bwd candle", |bn| {
        bn.iter(|| fwd_bwd(xg.gelu().expect("gelu"), &upl))
    });
    g.bench_function("head gelu fwd+bwd fused", |bn| {
        bn.iter(|| fwd_bwd(fused::gelu(xg).expect("gelu"), &upl))
    });
    g.finish();
}

criterion_group!(benches, train_ops);
criterion_main!(benches);
