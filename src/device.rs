//! Where the model runs and in which compute dtype: `--device` and `--dtype`
//! of every command that loads a model (`track`, `vqa`, `serve`, `profile`,
//! `parity`, `eval`).
//!
//! `auto` is the default of both: the first CUDA device when the binary is
//! built with `--features cuda` and a driver and device are present (else the
//! CPU), and the dtype [`default_compute_dtype`] picks for that device.

use candle_core::{DType, Device};

use crate::error::{Error, Result};

/// `--dtype`: the compute dtype, or `auto` for [`default_compute_dtype`].
/// Stored tensors of any float dtype are converted once at load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum DtypeArg {
    /// bf16 on CUDA and on a CPU with a packed bf16 kernel for full-width
    /// models, else f32 ([`default_compute_dtype`]).
    #[default]
    Auto,
    F32,
    F16,
    Bf16,
}

impl DtypeArg {
    /// The compute dtype on `device` for a model whose LLM is `llm_width`
    /// wide (`None`: unknown, taken as small).
    pub fn resolve(self, device: &Device, llm_width: Option<usize>) -> DType {
        match self {
            DtypeArg::Auto => default_compute_dtype(device, llm_width),
            DtypeArg::F32 => DType::F32,
            DtypeArg::F16 => DType::F16,
            DtypeArg::Bf16 => DType::BF16,
        }
    }
}

/// The compute dtype `--dtype auto` picks on `device`; the one place this
/// choice is made.
///
/// - **CUDA: bf16.** Half the memory of f32 (the 7B preset: ≈ 16 GB instead
///   of ≈ 31 GB, so it fits a 24 GB RTX 4090), tensor-core matmuls, and the
///   range of f32, so no overflow where f16 could (activations of a 7B LLM
///   reach past f16's 65 504 in some layers of some checkpoints).
/// - **CPU with a packed bf16 kernel** ([`crate::model::packed::kernel`]:
///   AVX-512 BF16), **LLM width ≥ [`PACKED_AUTO_MIN_WIDTH`]: bf16** — bf16
///   linear weights over f32 activations, 1.7–6× faster per layer than f32
///   and half the memory (docs/PERFORMANCE.md "CPU").
/// - **Otherwise on the CPU: f32.** candle's CPU matmul has no bf16 kernel
///   (it widens), so candle's bf16 saves memory but no time; and the small
///   models (tests, the shipped tiny default) keep f32's exactness, where
///   the kernel gains 20 %, not 3×.
pub fn default_compute_dtype(device: &Device, llm_width: Option<usize>) -> DType {
    let packed_cpu = crate::model::packed::kernel().is_some()
        && llm_width.is_some_and(|w| w >= PACKED_AUTO_MIN_WIDTH);
    if device.is_cuda() || packed_cpu {
        DType::BF16
    } else {
        DType::F32
    }
}

/// The LLM width from which `--dtype auto` picks bf16 on a CPU with the
/// packed kernel (the 7B's is 4096; the shipped tiny default's is far below).
pub const PACKED_AUTO_MIN_WIDTH: usize = 1024;

/// Parses `--device`: `auto`, `cpu`, `cuda` (= `cuda:0`) or `cuda:N`.
///
/// `auto` is the first CUDA device when this binary has CUDA support and a
/// driver with a device is present, else the CPU (it says so in the log).
/// An explicit `cuda` that cannot start is an error naming the cause
/// ([`Error::NoCuda`]) rather than a silent CPU fallback.
pub fn parse_device(s: &str) -> Result<Device> {
    match s {
        "cpu" => Ok(Device::Cpu),
        "auto" => Ok(auto_device()),
        "cuda" => cuda(0),
        _ => match s
            .strip_prefix("cuda:")
            .and_then(|n| n.parse::<usize>().ok())
        {
            Some(n) => cuda(n),
            None => Err(Error::Invalid(format!(
                "device `{s}`: use auto, cpu, cuda or cuda:N"
            ))),
        },
    }
}

/// The device `--device auto` resolves to (see [`parse_device`]).
pub fn auto_device() -> Device {
    if !candle_core::utils::cuda_is_available() {
        return Device::Cpu;
    }
    match cuda(0) {
        Ok(d) => d,
        Err(e) => {
            tracing::info!(reason = %e, "--device auto: running on the CPU");
            Device::Cpu
        }
    }
}

/// Opens CUDA device `n`, with a message that says what is missing.
fn cuda(n: usize) -> Result<Device> {
    if !candle_core::utils::cuda_is_available() {
        return Err(Error::NoCuda(
            "this binary is built without CUDA support; build it with \
             `cargo build --release --features cuda` (tools/build-cuda.sh)"
                .into(),
        ));
    }
    // A missing libcuda.so.1, or a stub driver, can make the driver API panic
    // instead of returning an error: both become the same message.
    match std::panic::catch_unwind(|| Device::new_cuda(n)) {
        Ok(Ok(d)) => Ok(d),
        Ok(Err(e)) => Err(Error::NoCuda(format!(
            "cuda:{n}: {} (is an NVIDIA driver ≥ 580 installed and the GPU visible? check nvidia-smi)",
            crate::error::candle_message(&e)
        ))),
        Err(p) => Err(Error::NoCuda(format!(
            "cuda:{n}: {} (is an NVIDIA driver ≥ 580 installed and the GPU visible? check nvidia-smi)",
            crate::engine::panic_message(p.as_ref())
        ))),
    }
}

/// Waits for the work queued on `device` to finish (a no-op on the CPU).
///
/// GPU kernels run asynchronously: without this, a stage's wall time is the
/// time to *queue* its kernels and the next stage that reads a result pays
/// for them. Only called where stage times are asked for
/// ([`crate::model::TrackVla::set_synced_timing`]); never on the serving path
/// just to time it.
pub fn synchronize(device: &Device) -> Result<()> {
    Ok(device.synchronize()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_dtype_on_cpu_follows_the_kernel_and_width_and_explicit_choices_are_kept() {
        let cpu = Device::Cpu;
        assert_eq!(DtypeArg::Auto.resolve(&cpu, None), DType::F32);
        assert_eq!(DtypeArg::Auto.resolve(&cpu, Some(128)), DType::F32);
        let wide = if crate::model::packed::kernel().is_some() {
            DType::BF16
        } else {
            DType::F32
        };
        assert_eq!(DtypeArg::Auto.resolve(&cpu, Some(4096)), wide);
        for w in [None, Some(4096)] {
            assert_eq!(DtypeArg::Bf16.resolve(&cpu, w), DType::BF16);
            assert_eq!(DtypeArg::F16.resolve(&cpu, w), DType::F16);
            assert_eq!(DtypeArg::F32.resolve(&cpu, w), DType::F32);
        }
    }

    #[test]
    fn device_names_parse_and_bad_ones_are_refused() {
        assert!(parse_device("cpu").unwrap().is_cpu());
        assert!(matches!(parse_device("gpu"), Err(Error::Invalid(_))));
        assert!(matches!(parse_device("cuda:x"), Err(Error::Invalid(_))));
        // Without a usable GPU (CI, this build without the feature) `auto` is
        // the CPU and `cuda` a clear error, not the bare candle message.
        if auto_device().is_cpu() {
            assert!(parse_device("auto").unwrap().is_cpu());
            let e = parse_device("cuda").unwrap_err();
            assert!(matches!(e, Error::NoCuda(_)), "{e}");
            assert!(
                e.to_string().starts_with("no CUDA driver/device found: "),
                "{e}"
            );
        }
    }
}
