//! The fused training kernels (`model::fused`) against the differentiable
//! compositions they replace, forward + backward, side by side in one run, on
//! a quarter of a tracking batch's attention scores (8 sequences × 4 heads ×
//! 276 tokens) and its hidden states (8 × 276 × 128).
//!
//! `cargo bench --bench train_ops`

use std::time::Duration;

use candle_core::{Device, Tensor, Var, D};
use criterion::{criterion_group, criterion_main, Criterion};
use trackvla::model::{fused, llama};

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
    g.finish();
}

criterion_group!(benches, train_ops);
criterion_main!(benches);
