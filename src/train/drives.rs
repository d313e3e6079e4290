//! A cache of DAgger drives on disk (`trackvla train --drives DIR`): what each
//! `--dagger` checkpoint executed in its episodes, so another run replays
//! those episodes (the same states, relabelled by its own teacher) without the
//! checkpoint's forward passes, which are most of a DAgger collection's time.
//!
//! One safetensors file per checkpoint: tensor `plans` (f32, every executed
//! step's plan, episode after episode), metadata `key` (what the drives
//! depend on; a file whose key differs is driven again) and `episodes` (task,
//! seed, step count and the student's statistics per episode), both JSON.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::sim::episode::Task;
use crate::train::data::Drive;

/// Everything a checkpoint's DAgger episodes depend on besides the code: the
/// checkpoint's weights and the collection options that pick and drive the
/// episodes (the teacher is not in it: it only labels the states).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriveKey {
    /// FNV-1a (64 bit, hex) of the checkpoint's `model.safetensors`.
    pub model_hash: String,
    pub seed: u64,
    pub episodes: usize,
    pub tasks: Vec<Task>,
    pub max_steps: usize,
    pub perturb: f32,
    pub beta: f32,
    pub block: usize,
}

/// FNV-1a over `bytes`, as hex: a content check, not a cryptographic one.
pub fn fnv1a_hex(bytes: &[u8]) -> String {
    let h = bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    });
    format!("{h:016x}")
}

/// Hash of the checkpoint folder's weights, for [`DriveKey::model_hash`].
pub fn checkpoint_hash(dir: &Path) -> Result<String> {
    let path = dir.join("model.safetensors");
    let bytes = std::fs::read(&path).map_err(|source| Error::Io { path, source })?;
    Ok(fnv1a_hex(&bytes))
}

#[derive(Serialize, Deserialize)]
struct EpisodeMeta {
    task: Task,
    seed: u64,
    steps: usize,
    waypoints: usize,
    student_steps: usize,
    student_err_sum: f64,
}

/// A cache file at `path` that cannot be used, and why.
pub(crate) fn bad(path: &Path, message: impl std::fmt::Display) -> Error {
    Error::Weights {
        file: path.display().to_string(),
        message: message.to_string(),
    }
}

/// Little-endian f32 bytes (a safetensors F32 tensor's data) as values.
pub(crate) fn f32_values(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Writes `drives` under `key` to `path` (its folder created).
pub fn save(path: &Path, key: &DriveKey, drives: &[Drive]) -> Result<()> {
    let mut episodes = Vec::with_capacity(drives.len());
    let mut flat: Vec<u8> = Vec::new();
    let mut rows = 0;
    for d in drives {
        let waypoints = d.plans.first().map_or(0, Vec::len);
        if d.plans.iter().any(|p| p.len() != waypoints) {
            return Err(bad(path, "an episode's plans differ in length"));
        }
        for w in d.plans.iter().flatten() {
            w.iter().for_each(|v| flat.extend(v.to_le_bytes()));
        }
        rows += d.plans.len() * waypoints;
        episodes.push(EpisodeMeta {
            task: d.task,
            seed: d.seed,
            steps: d.plans.len(),
            waypoints,
            student_steps: d.student_steps,
            student_err_sum: d.student_err_sum,
        });
    }
    let meta = HashMap::from([
        (
            "key".to_string(),
            serde_json::to_string(key).map_err(|e| bad(path, e))?,
        ),
        (
            "episodes".to_string(),
            serde_json::to_string(&episodes).map_err(|e| bad(path, e))?,
        ),
    ]);
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![rows, 3], &flat)
        .map_err(|e| bad(path, e))?;
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|source| Error::Io {
            path: parent.to_path_buf(),
            source,
        })?;
    }
    safetensors::serialize_to_file([("plans", view)], Some(meta), path).map_err(|e| bad(path, e))
}

/// Reads the drives at `path` if they were recorded under `key`: `Ok(None)`
/// when the file is missing or its key differs (logged: they are driven
/// again), an error when it is unreadable.
pub fn load(path: &Path, key: &DriveKey) -> Result<Option<Vec<Drive>>> {
    if !path.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(path, e))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(path, e))?;
    let meta = header
        .metadata()
        .as_ref()
        .ok_or_else(|| bad(path, "no metadata"))?;
    let field = |name: &str| {
        meta.get(name)
            .ok_or_else(|| bad(path, format!("no `{name}` metadata")))
    };
    let stored: DriveKey = serde_json::from_str(field("key")?).map_err(|e| bad(path, e))?;
    if &stored != key {
        tracing::warn!(
            path = %path.display(),
            ?stored,
            wanted = ?key,
            "recorded drives are for another checkpoint or options; driving again"
        );
        return Ok(None);
    }
    let episodes: Vec<EpisodeMeta> =
        serde_json::from_str(field("episodes")?).map_err(|e| bad(path, e))?;
    let plans = st.tensor("plans").map_err(|e| bad(path, e))?;
    if plans.dtype() != safetensors::Dtype::F32 {
        return Err(bad(path, "`plans` is not f32"));
    }
    let values = f32_values(plans.data());
    let total: usize = episodes.iter().map(|e| e.steps * e.waypoints * 3).sum();
    if total != values.len() {
        return Err(bad(
            path,
            format!("{} plan values, the episodes need {total}", values.len()),
        ));
    }
    let mut at = 0;
    let drives = episodes
        .into_iter()
        .map(|e| {
            let plans = (0..e.steps)
                .map(|_| {
                    (0..e.waypoints)
                        .map(|_| {
                            let w = [values[at], values[at + 1], values[at + 2]];
                            at += 3;
                            w
                        })
                        .collect()
                })
                .collect();
            Drive {
                task: e.task,
                seed: e.seed,
                plans,
                student_steps: e.student_steps,
                student_err_sum: e.student_err_sum,
            }
        })
        .collect();
    Ok(Some(drives))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key() -> DriveKey {
        DriveKey {
            model_hash: fnv1a_hex(b"weights"),
            seed: 7,
            episodes: 2,
            tasks: vec![Task::Stt, Task::Dt],
            max_steps: 300,
            perturb: 0.35,
            beta: 0.3,
            block: 10,
        }
    }

    /// A saved file reads back bit for bit under its key, and is ignored
    /// under any other.
    #[test]
    fn drives_round_trip_under_their_key_only() {
        let drives = vec![
            Drive {
                task: Task::Stt,
                seed: u64::MAX - 3,
                plans: vec![vec![[0.1, -2.5e-7, f32::MIN_POSITIVE]; 10]; 3],
                student_steps: 2,
                student_err_sum: 0.1 + 0.2,
            },
            Drive {
                task: Task::Dt,
                seed: 5,
                plans: vec![vec![[1.0, 2.0, 3.0]; 4], vec![[-1.0, 0.5, 7.25]; 4]],
                student_steps: 0,
                student_err_sum: 0.0,
            },
        ];
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("sub/0-d7.safetensors");
        save(&path, &key(), &drives).expect("save");
        assert_eq!(load(&path, &key()).expect("load"), Some(drives));
        let other = DriveKey {
            model_hash: fnv1a_hex(b"weight5"),
            ..key()
        };
        assert_eq!(load(&path, &other).expect("load"), None);
        let other = DriveKey { beta: 0.2, ..key() };
        assert_eq!(load(&path, &other).expect("load"), None);
        assert_eq!(load(&dir.path().join("none"), &key()).expect("load"), None);
        std::fs::write(&path, b"not safetensors").expect("write");
        assert!(load(&path, &key()).is_err());
    }

    /// FNV-1a's published test vectors.
    #[test]
    fn fnv1a_matches_its_reference_values() {
        assert_eq!(fnv1a_hex(b""), "cbf29ce484222325");
        assert_eq!(fnv1a_hex(b"a"), "af63dc4c8601ec8c");
        assert_eq!(fnv1a_hex(b"foobar"), "85944171f73967e8");
    }
}
