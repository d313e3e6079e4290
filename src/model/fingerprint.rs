//! A model's fingerprint: a short name for "these weights, this config, this
//! compute dtype", so replicas of a fleet that share a session store only
//! share sessions when their history tokens mean the same thing.
//!
//! For a checkpoint folder it hashes, for every model file directly in it
//! (`*.json`, `*.safetensors`, `*.bin`, `*.pth`, `*.gguf`, `*.model`: the
//! config, tokenizer and weights; a stray README or log does not count),
//! sorted by name, the name, the length, the first MiB (the config, the tokenizer,
//! every safetensors header whole), 16 evenly spaced 64 KiB samples and the
//! last 64 KiB — about 2 MiB read per file whatever its size, so a 14 GB
//! checkpoint is fingerprinted in well under a second. Two fine-tunes of one
//! base differ in every sample; a change confined to bytes no sample reads
//! would go unnoticed (documented in docs/SERVER.md). For a preset it hashes
//! the preset's name and seed. The compute dtype, the quantisation and the
//! crate version are always part of it.

use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use candle_core::DType;
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};

const HEAD: u64 = 1 << 20;
const SAMPLE: u64 = 64 << 10;
const SAMPLES: u64 = 16;

fn io_err(path: &Path, e: std::io::Error) -> Error {
    Error::Weights {
        file: path.display().to_string(),
        message: format!("fingerprinting: {e}"),
    }
}

fn hash_file(h: &mut Sha256, path: &Path) -> Result<()> {
    let mut f = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    let len = f.metadata().map_err(|e| io_err(path, e))?.len();
    h.update(len.to_le_bytes());
    let mut read_at = |offset: u64, n: u64| -> Result<()> {
        let n = n.min(len.saturating_sub(offset));
        let mut buf = vec![0u8; n as usize];
        f.seek(SeekFrom::Start(offset))
            .and_then(|_| f.read_exact(&mut buf))
            .map_err(|e| io_err(path, e))?;
        h.update(&buf);
        Ok(())
    };
    read_at(0, HEAD)?;
    if len > HEAD {
        for i in 0..SAMPLES {
            read_at(HEAD + (len - HEAD) / SAMPLES * i, SAMPLE)?;
        }
        read_at(len.saturating_sub(SAMPLE), SAMPLE)?;
    }
    Ok(())
}

/// Whether `p` can hold part of a model (config, tokenizer, weights).
fn is_model_file(p: &Path) -> bool {
    let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("");
    matches!(
        ext,
        "json" | "safetensors" | "bin" | "pth" | "gguf" | "model"
    )
}

/// The fingerprint of `model` (a folder or a preset name, as `--model`
/// takes it) loaded in `dtype`, with `quantize` (its flag value) and `seed`
/// (used by presets only, whose random weights also depend on the kind of
/// device that drew them: `cpu` or `cuda`; `cpu+KERNEL` for bf16 linear
/// layers packed for that CPU kernel): 16 hex digits.
pub fn fingerprint(
    model: &str,
    dtype: DType,
    quantize: Option<&str>,
    seed: u64,
    device_kind: &str,
) -> Result<String> {
    let mut h = Sha256::new();
    h.update(b"trackvla-fingerprint-1\0");
    h.update(env!("CARGO_PKG_VERSION").as_bytes());
    h.update([0]);
    h.update(dtype.as_str().as_bytes());
    h.update([0]);
    h.update(quantize.unwrap_or("none").as_bytes());
    h.update([0]);
    let dir = Path::new(model);
    if dir.is_dir() {
        let mut files: Vec<_> = std::fs::read_dir(dir)
            .map_err(|e| io_err(dir, e))?
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.is_file() && is_model_file(p))
            .collect();
        files.sort();
        for p in files {
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned());
            h.update(name.unwrap_or_default().as_bytes());
            h.update([0]);
            hash_file(&mut h, &p)?;
        }
    } else {
        h.update(b"preset\0");
        h.update(model.as_bytes());
        h.update(seed.to_le_bytes());
        h.update(device_kind.as_bytes());
    }
    let digest = h.finalize();
    Ok(digest[..8].iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, bytes: &[u8]) {
        std::fs::write(dir.join(name), bytes).expect("write");
    }

    #[test]
    fn same_files_same_print_and_any_sampled_change_differs() {
        let a = tempfile::tempdir().expect("dir");
        let b = tempfile::tempdir().expect("dir");
        let big: Vec<u8> = (0..3_000_000u32).map(|i| (i * 7 % 251) as u8).collect();
        for d in [a.path(), b.path()] {
            write(d, "config.json", b"{\"x\": 1}");
            write(d, "model.safetensors", &big);
        }
        let pa = |dir: &Path, dt| {
            fingerprint(&dir.display().to_string(), dt, None, 0, "cpu").expect("fp")
        };
        assert_eq!(
            pa(a.path(), DType::F32),
            pa(b.path(), DType::F32),
            "folder name is not part of it"
        );
        assert_eq!(pa(a.path(), DType::F32).len(), 16);
        assert_ne!(pa(a.path(), DType::F32), pa(a.path(), DType::BF16), "dtype");
        assert_ne!(
            pa(a.path(), DType::F32),
            fingerprint(
                &a.path().display().to_string(),
                DType::F32,
                Some("q8_0"),
                0,
                "cpu"
            )
            .expect("fp"),
            "quantisation"
        );
        // A change in the header, in a sample, at the tail, or in the config.
        for at in [10usize, (1 << 20) + 5, big.len() - 3] {
            let mut changed = big.clone();
            changed[at] ^= 1;
            write(b.path(), "model.safetensors", &changed);
            assert_ne!(
                pa(a.path(), DType::F32),
                pa(b.path(), DType::F32),
                "byte {at}"
            );
        }
        write(b.path(), "model.safetensors", &big);
        write(b.path(), "README.md", b"a note");
        assert_eq!(
            pa(a.path(), DType::F32),
            pa(b.path(), DType::F32),
            "not a model file"
        );
        write(b.path(), "config.json", b"{\"x\": 2}");
        assert_ne!(pa(a.path(), DType::F32), pa(b.path(), DType::F32), "config");
    }

    #[test]
    fn presets_differ_by_name_and_seed() {
        let f = |m: &str, s| fingerprint(m, DType::F32, None, s, "cpu").expect("fp");
        assert_eq!(f("tiny", 0), f("tiny", 0));
        assert_ne!(
            f("tiny", 0),
            fingerprint("tiny", DType::F32, None, 0, "cuda").expect("fp"),
            "GPU-drawn preset weights differ"
        );
        assert_ne!(f("tiny", 0), f("tiny", 1));
        assert_ne!(f("tiny", 0), f("trackvla-7b", 0));
    }
}
