//! The model's linear layer `x Wᵀ + b`: a candle tensor (training, GPUs, f32
//! and f16 on the CPU, and the fallback), or bf16 packed once at load for the
//! CPU's bf16 dot-product kernel ([`super::packed`]).
//!
//! A packed layer takes and returns f32: with `--dtype bf16` on a CPU that
//! has the kernel, the weights of every linear layer are bf16 and their
//! products accumulate in f32, while norms, softmax, rotary embeddings, the
//! KV cache and the residual stream stay f32 (candle's CPU elementwise kernels
//! are slower in bf16 than in f32, and the residual stream keeps its precision).

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Module, Shape, Tensor};
use half::bf16;

pub use super::packed::Activation;
use super::packed::{apply_activation, Kernel, PackedBf16};
use crate::error::{Error, Result};

/// A linear layer, dense or packed.
#[derive(Debug, Clone)]
pub enum Linear {
    Dense(candle_nn::Linear),
    Packed(Arc<PackedLinear>),
}

/// A weight packed in bf16 with its bias in f32.
#[derive(Debug)]
pub struct PackedLinear {
    w: PackedBf16,
    bias: Option<Vec<f32>>,
    kernel: Kernel,
}

impl Linear {
    /// A dense layer over candle tensors.
    pub fn dense(w: Tensor, b: Option<Tensor>) -> Self {
        Linear::Dense(candle_nn::Linear::new(w, b))
    }

    /// A packed layer from a weight `(out, in)` of any float dtype and an
    /// optional bias `(out)`, both on the CPU; the tensors are not kept.
    pub fn packed(w: &Tensor, b: Option<&Tensor>, kernel: Kernel) -> Result<Self> {
        let (n, k) = w.dims2()?;
        if !w.device().is_cpu() {
            return Err(Error::Invalid("packed bf16 weights live on the CPU".into()));
        }
        let w = w.contiguous()?;
        let packed = match w.dtype() {
            DType::BF16 => PackedBf16::pack(&w.flatten_all()?.to_vec1::<bf16>()?, n, k, |v| v),
            DType::F16 => PackedBf16::pack(&w.flatten_all()?.to_vec1::<half::f16>()?, n, k, |v| {
                bf16::from_f32(v.to_f32())
            }),
            _ => PackedBf16::pack(
                &w.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?,
                n,
                k,
                bf16::from_f32,
            ),
        };
        let bias = match b {
            Some(b) => {
                let v = b.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
                if v.len() != n {
                    return Err(Error::Invalid(format!(
                        "linear bias of {} for {n} outputs",
                        v.len()
                    )));
                }
                Some(v)
            }
            None => None,
        };
        Ok(Linear::Packed(Arc::new(PackedLinear {
            w: packed,
            bias,
            kernel,
        })))
    }

    /// The dtype the layer takes and returns.
    pub fn dtype(&self) -> DType {
        match self {
            Linear::Dense(l) => l.weight().dtype(),
            Linear::Packed(_) => DType::F32,
        }
    }

    /// The device of the weight.
    pub fn device(&self) -> Device {
        match self {
            Linear::Dense(l) => l.weight().device().clone(),
            Linear::Packed(_) => Device::Cpu,
        }
    }

    /// The candle layer, when dense (training and its fused paths use it).
    pub fn as_dense(&self) -> Option<&candle_nn::Linear> {
        match self {
            Linear::Dense(l) => Some(l),
            Linear::Packed(_) => None,
        }
    }

    /// The weight `(out, in)` as f32 on the host (quantization starts here).
    pub fn weight_f32(&self) -> Result<Tensor> {
        match self {
            Linear::Dense(l) => Ok(l.weight().to_device(&Device::Cpu)?.to_dtype(DType::F32)?),
            Linear::Packed(p) => Ok(Tensor::from_vec(
                p.w.unpack(),
                (p.w.n(), p.w.k()),
                &Device::Cpu,
            )?),
        }
    }

    /// `act(x Wᵀ + b)`; a packed layer applies `act` in the same call (one
    /// pass over its output, vectorized), a dense one with candle's op.
    pub fn forward_act(&self, x: &Tensor, act: Activation) -> candle_core::Result<Tensor> {
        match self {
            Linear::Dense(l) => match act {
                Activation::GeluErf => l.forward(x)?.gelu_erf(),
            },
            Linear::Packed(p) => packed_forward(p, x, Some(act)),
        }
    }
}

fn packed_forward(
    p: &Arc<PackedLinear>,
    x: &Tensor,
    act: Option<Activation>,
) -> candle_core::Result<Tensor> {
    let dt = x.dtype();
    let x = x.to_dtype(DType::F32)?.contiguous()?;
    x.apply_op1_no_bwd(&PackedOp(p.clone(), act))?.to_dtype(dt)
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Linear::Dense(l) => l.forward(x),
            Linear::Packed(p) => packed_forward(p, x, None),
        }
    }
}

struct PackedOp(Arc<PackedLinear>, Option<Activation>);

impl CustomOp1 for PackedOp {
    fn name(&self) -> &'static str {
        "packed-bf16-linear"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let p = &self.0;
        let CpuStorage::F32(data) = storage else {
            candle_core::bail!(
                "packed linear: f32 input expected, got {:?}",
                candle_core::backend::BackendStorage::dtype(storage)
            );
        };
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("packed linear: contiguous input expected");
        };
        let mut dims = layout.dims().to_vec();
        let k = dims.last().copied().unwrap_or(0);
        if k != p.w.k() {
            candle_core::bail!("packed linear: input width {k}, weight takes {}", p.w.k());
        }
        let m = (end - start).checked_div(k).unwrap_or(0);
        let mut y =
            p.w.matmul(p.kernel, &data[start..end], m, p.bias.as_deref());
        if let Some(act) = self.1 {
            apply_activation(&mut y, act);
        }
        if let Some(last) = dims.last_mut() {
            *last = p.w.n();
        }
        Ok((CpuStorage::F32(y), Shape::from(dims)))
    }
}
