//! The fused training kernels (`model::fused`) against the differentiable
//! compositions they replace, forward + backward, side by side in one run, on
//! a quarter of a tracking batch's attention scores (8 sequences × 4 heads ×
//! 276 tokens) and its hidden states (8 × 276 × 128).
//!
//! `cargo bench --bench train_ops`

use std::time::Duration;

use candle_core::{Device, Tensor, Var, D};
use criterion::{criterion_group, criterion_main, Criterion};
use trackvla::model::fused;

fn var(shape: &[usize]) -> Var {
    let t = Tensor::randn(0f32, 1.0, shape, &Device::Cpu).expect("randn");
    Var::from_tensor(&t).expect("var")
}

/// Left padding by sequence index, causal (the training batches' mask).
fn mask(b: usize, l: usize) -> Tensor {
    let mut v = Vec::with_capacity(b * l * l);
    for p in 0..b {
        for i in 0..l {
            for j in 0..l {
                let ok = j <= i && (j >= p || j == i);
                v.push(if ok { 0f32 } else { f32::NEG_INFINITY });
            }
        }
    }
    Tensor::from_vec(v, (b, 1, l, l), &Device::Cpu).expect("mask")
}

fn train_ops(c: &mut Criterion) {
    let (b, h, l, d) = (8, 4, 276, 128);
    let mut g = c.benchmark_group("train-ops");
    g.sample_size(10);
    g.warm_up_time(Duration::from_millis(500));
    g.measurement_time(Duration::from_secs(4));
    let x = var(&[b, h, l, l]);
    let m = mask(b, l);
    let up = Tensor::randn(0f32, 1.0, (b, h, l, l), &Device::Cpu).expect("randn");
    g.bench_function("masked softmax fwd+bwd composed", |bn| {
        bn.iter(|| {
            let y =
                candle_nn::ops::softmax(&x.as_tensor().broadcast_add(&m).expect("add"), D::Minus1)
                    .expect("softmax");
            (y * &up)
                .expect("mul")
                .sum_all()
                .expect("sum")
                .backward()
                .expect("bwd")
        })
    });
    g.bench_function("masked softmax fwd+bwd fused", |bn| {
        bn.iter(|| {
            let y = fused::masked_softmax(x.as_tensor(), &m).expect("softmax");
            (y * &up)
                .expect("mul")
                .sum_all()
                .expect("sum")
                .backward()
                .expect("bwd")
        })
    });
    let hx = var(&[b, l, d]);
    let w = var(&[d]);
    let uph = Tensor::randn(0f32, 1.0, (b, l, d), &Device::Cpu).expect("randn");
    g.bench_function("rms norm fwd+bwd composed", |bn| {
        bn.iter(|| {
            let y =
                candle_nn::ops::rms_norm_slow(hx.as_tensor(), w.as_tensor(), 1e-5).expect("rms");
            (y * &uph)
                .expect("mul")
                .sum_all()
                .expect("sum")
                .backward()
                .expect("bwd")
        })
    });
    g.bench_function("rms norm fwd+bwd fused", |bn| {
        bn.iter(|| {
            let y = fused::rms_norm(hx.as_tensor(), w.as_tensor(), 1e-5).expect("rms");
            (y * &uph)
                .expect("mul")
                .sum_all()
                .expect("sum")
                .backward()
                .expect("bwd")
        })
    });
    g.finish();
}

criterion_group!(benches, train_ops);
criterion_main!(benches);
