//! The byte form of what a session keeps in the shared store: history
//! frames (coarse tokens, exact, in the model's compute dtype) and the
//! session's noise setting.
//!
//! A frame is `TVH1`, the dtype code, the rank, each dim as `u32` LE, then
//! the values as they lie in memory (little-endian on every supported
//! target). Keeping the compute dtype rather than widening to f32 makes a
//! failover exact and the entry small (≈ 11 KB per frame for the 7B in bf16).

use candle_core::{DType, Device, Tensor};

use crate::model::{HistoryFrame, Noise};

use super::StoreError;

const MAGIC: &[u8; 4] = b"TVH1";

fn dtype_code(d: DType) -> Result<u8, StoreError> {
    Ok(match d {
        DType::F32 => 0,
        DType::F16 => 1,
        DType::BF16 => 2,
        other => {
            return Err(StoreError::Codec(format!(
                "history tokens in {} cannot be stored",
                other.as_str()
            )))
        }
    })
}

fn dtype_of(code: u8) -> Result<DType, StoreError> {
    match code {
        0 => Ok(DType::F32),
        1 => Ok(DType::F16),
        2 => Ok(DType::BF16),
        c => Err(StoreError::Codec(format!("unknown dtype code {c}"))),
    }
}

fn codec(e: candle_core::Error) -> StoreError {
    StoreError::Codec(e.to_string())
}

/// The stored bytes of one history frame.
pub fn encode_frame(frame: &HistoryFrame) -> Result<Vec<u8>, StoreError> {
    let t = frame.coarse();
    let dims = t.dims();
    let mut out =
        Vec::with_capacity(6 + 4 * dims.len() + t.elem_count() * t.dtype().size_in_bytes());
    out.extend_from_slice(MAGIC);
    out.push(dtype_code(t.dtype())?);
    out.push(dims.len() as u8);
    for &d in dims {
        out.extend_from_slice(&(d as u32).to_le_bytes());
    }
    let flat = t
        .to_device(&Device::Cpu)
        .and_then(|t| t.flatten_all())
        .map_err(codec)?;
    match t.dtype() {
        DType::F32 => {
            for x in flat.to_vec1::<f32>().map_err(codec)? {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        DType::F16 => {
            for x in flat.to_vec1::<half::f16>().map_err(codec)? {
                out.extend_from_slice(&x.to_bits().to_le_bytes());
            }
        }
        DType::BF16 => {
            for x in flat.to_vec1::<half::bf16>().map_err(codec)? {
                out.extend_from_slice(&x.to_bits().to_le_bytes());
            }
        }
        other => {
            return Err(StoreError::Codec(format!(
                "history tokens in {} cannot be stored",
                other.as_str()
            )))
        }
    }
    Ok(out)
}

/// One history frame from its stored bytes, on `device`, in the dtype it
/// was stored in; refused when it is not `dtype` (a store shared by replicas
/// running another compute dtype).
pub fn decode_frame(
    bytes: &[u8],
    dtype: DType,
    device: &Device,
) -> Result<HistoryFrame, StoreError> {
    let bad = |m: &str| StoreError::Codec(format!("stored history frame: {m}"));
    if bytes.len() < 6 || &bytes[..4] != MAGIC {
        return Err(bad("not a history frame"));
    }
    let stored = dtype_of(bytes[4])?;
    if stored != dtype {
        return Err(bad(&format!(
            "stored in {}, the model computes in {}",
            stored.as_str(),
            dtype.as_str()
        )));
    }
    let rank = bytes[5] as usize;
    let data_at = 6 + 4 * rank;
    if bytes.len() < data_at {
        return Err(bad("cut short"));
    }
    let dims: Vec<usize> = bytes[6..data_at]
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as usize)
        .collect();
    let n = dims
        .iter()
        .try_fold(dtype.size_in_bytes(), |acc, &d| acc.checked_mul(d));
    let data = &bytes[data_at..];
    if n != Some(data.len()) {
        return Err(bad("size does not match its shape"));
    }
    let t = Tensor::from_raw_buffer(data, dtype, &dims, device).map_err(codec)?;
    HistoryFrame::new(&t).map_err(|e| StoreError::Codec(e.to_string()))
}

/// `zero` or `seed:N`; a session's noise is never a given tensor.
pub fn encode_noise(noise: &Noise) -> Result<String, StoreError> {
    match noise {
        Noise::Zero => Ok("zero".into()),
        Noise::Seed(s) => Ok(format!("seed:{s}")),
        Noise::Given(_) => Err(StoreError::Codec(
            "a session's noise is zero or seeded".into(),
        )),
    }
}

pub fn decode_noise(s: &str) -> Result<Noise, StoreError> {
    if s == "zero" {
        return Ok(Noise::Zero);
    }
    s.strip_prefix("seed:")
        .and_then(|n| n.parse().ok())
        .map(Noise::Seed)
        .ok_or_else(|| StoreError::Codec(format!("stored noise `{s}`")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(dtype: DType) -> HistoryFrame {
        let t = Tensor::arange(0f32, 24.0, &Device::Cpu)
            .and_then(|t| (t * 0.37)?.sin())
            .and_then(|t| t.reshape((4, 6)))
            .and_then(|t| t.to_dtype(dtype))
            .expect("tensor");
        HistoryFrame::new(&t).expect("frame")
    }

    #[test]
    fn frames_round_trip_bit_exact_in_each_dtype() {
        for dtype in [DType::F32, DType::F16, DType::BF16] {
            let f = frame(dtype);
            let bytes = encode_frame(&f).expect("encode");
            assert_eq!(bytes.len(), 6 + 8 + 24 * dtype.size_in_bytes());
            let back = decode_frame(&bytes, dtype, &Device::Cpu).expect("decode");
            assert_eq!(back.coarse().dims(), &[4, 6]);
            assert_eq!(back.coarse().dtype(), dtype);
            let a = f
                .coarse()
                .to_dtype(DType::F32)
                .and_then(|t| t.to_vec2::<f32>());
            let b = back
                .coarse()
                .to_dtype(DType::F32)
                .and_then(|t| t.to_vec2::<f32>());
            assert_eq!(a.expect("a"), b.expect("b"), "{dtype:?}");
        }
    }

    #[test]
    fn corrupt_or_foreign_frames_are_refused() {
        let bytes = encode_frame(&frame(DType::F32)).expect("encode");
        assert!(
            decode_frame(&bytes, DType::BF16, &Device::Cpu).is_err(),
            "other dtype"
        );
        assert!(decode_frame(&bytes[..bytes.len() - 1], DType::F32, &Device::Cpu).is_err());
        assert!(decode_frame(&bytes[..5], DType::F32, &Device::Cpu).is_err());
        assert!(decode_frame(b"nope, not a frame", DType::F32, &Device::Cpu).is_err());
    }

    #[test]
    fn noise_round_trips() {
        for n in [Noise::Zero, Noise::Seed(0), Noise::Seed(u64::MAX)] {
            let s = encode_noise(&n).expect("encode");
            let back = decode_noise(&s).expect("decode");
            assert_eq!(format!("{n:?}"), format!("{back:?}"));
        }
        assert!(decode_noise("seed:x").is_err());
        assert!(decode_noise("").is_err());
    }
}
