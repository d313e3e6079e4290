//! Cross-modality projector (paper §3, LLaVA `mlp2x_gelu`): Linear(C→D) →
//! GELU (erf) → Linear(D→D). Names `model.mm_projector.{0,2}`.

use super::linear::{Activation, Linear};
use candle_core::{Module, Tensor};

use crate::error::Result;
use crate::weights::Vb;

pub struct Projector {
    fc0: Linear,
    fc2: Linear,
}

impl Projector {
    pub fn load(vb: Vb, in_dim: usize, out_dim: usize) -> Result<Self> {
        Ok(Self {
            fc0: vb.pp("0").linear(in_dim, out_dim, true)?,
            fc2: vb.pp("2").linear(out_dim, out_dim, true)?,
        })
    }

    /// `(…, C)` → `(…, D)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = x.to_dtype(self.fc0.dtype())?;
        Ok(self
            .fc2
            .forward(&self.fc0.forward_act(&x, Activation::GeluErf)?)?)
    }
}
