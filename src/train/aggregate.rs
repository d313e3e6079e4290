//! The collected training aggregate and its frozen tower's tokens on disk
//! (`trackvla train --data-cache DIR`): a run continued on the same episodes,
//! DAgger drives and tower (m1 → m2 → m3 …) loads them in seconds instead of
//! simulating, rendering and encoding every frame again (≈ 38 of m2's 100
//! minutes).
//!
//! Two files: `tokens.safetensors` holds per split (`data`, `val`) the tokens
//! (`fine`, `coarse`, f32) and the frame labels (`cover`, `global`, `who`:
//! shirt, pants, man, depth per cell, shirt −1 where no one is); `items.json`
//! holds the key (everything the aggregate depends on besides the code), the
//! samples and texts. The items are written last, so a run stopped while
//! writing leaves no pair that reads as valid.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::train::data::Collected;
use crate::train::drives::{bad, f32_values};
use crate::train::pretrain::{FrameLabels, PersonLabel};
use crate::train::{FrameBank, TrackItem, VqaItem};

/// Format version inside the key: a file of another layout is rebuilt.
const VERSION: u32 = 1;

/// One split's samples (its frames are in `tokens.safetensors`).
#[derive(Serialize, Deserialize)]
struct Items {
    frames: usize,
    track: Vec<TrackItem>,
    vqa: Vec<VqaItem>,
    texts: BTreeSet<String>,
    episodes: usize,
    student_steps: usize,
    student_err_sum: f64,
}

#[derive(Serialize, Deserialize)]
struct ItemsFile {
    version: u32,
    key: serde_json::Value,
    data: Items,
    val: Items,
}

/// A loaded aggregate: the training and held-out splits (no crops: their
/// tokens are in the banks) and their banks.
pub struct Aggregate {
    pub data: Collected,
    pub val: Collected,
    pub bank: FrameBank,
    pub val_bank: FrameBank,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn paths(dir: &Path) -> (PathBuf, PathBuf) {
    (dir.join("tokens.safetensors"), dir.join("items.json"))
}

/// FNV-1a (hex) over the named tensors in name order, as f32: identifies a
/// frozen tower (whose tokens the aggregate holds) independently of the
/// checkpoint file around it.
pub fn tensors_hash(named: &[(String, Tensor)]) -> Result<String> {
    let mut sorted: Vec<&(String, Tensor)> = named.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(&b.0));
    let mut bytes = Vec::new();
    for (name, t) in sorted {
        bytes.extend(name.as_bytes());
        for d in t.dims() {
            bytes.extend((*d as u64).to_le_bytes());
        }
        for v in t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()? {
            bytes.extend(v.to_le_bytes());
        }
    }
    Ok(crate::train::drives::fnv1a_hex(&bytes))
}

fn f32_bytes(values: impl IntoIterator<Item = f32>) -> Vec<u8> {
    values.into_iter().flat_map(f32::to_le_bytes).collect()
}

/// A tensor to write: name, shape, little-endian f32 bytes.
type Raw = (String, Vec<usize>, Vec<u8>);

/// The split's tensors.
fn split_tensors(split: &str, bank: &FrameBank, labels: &[FrameLabels]) -> Result<Vec<Raw>> {
    let n = bank.len();
    if labels.len() != n || bank.fine.len() != bank.coarse.len() {
        return Err(Error::Invalid(format!(
            "{split}: {} fine, {} coarse token sets, {} labels",
            bank.fine.len(),
            bank.coarse.len(),
            labels.len()
        )));
    }
    let mut out = Vec::new();
    for (name, frames) in [("fine", &bank.fine), ("coarse", &bank.coarse)] {
        let dims = frames.first().map_or(vec![0, 0], |t| t.dims().to_vec());
        let mut bytes = Vec::with_capacity(n * dims.iter().product::<usize>() * 4);
        for t in frames.iter() {
            if t.dims() != dims.as_slice() {
                return Err(Error::Invalid(format!(
                    "{split}.{name}: frames differ in shape"
                )));
            }
            bytes.extend(f32_bytes(
                t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?,
            ));
        }
        out.push((format!("{split}.{name}"), [vec![n], dims].concat(), bytes));
    }
    let cells = labels.first().map_or(0, |l| l.cover.len());
    let global = labels.first().map_or(0, |l| l.global.len());
    if labels
        .iter()
        .any(|l| l.cover.len() != cells || l.who.len() != cells || l.global.len() != global)
    {
        return Err(Error::Invalid(format!(
            "{split}: frame labels differ in size"
        )));
    }
    let who = labels.iter().flat_map(|l| {
        l.who.iter().flat_map(|w| match w {
            Some(p) => [
                p.shirt as f32,
                p.pants as f32,
                f32::from(u8::from(p.man)),
                p.depth,
            ],
            None => [-1.0, 0.0, 0.0, 0.0],
        })
    });
    out.push((format!("{split}.who"), vec![n, cells, 4], f32_bytes(who)));
    let cover = labels.iter().flat_map(|l| l.cover.iter().copied());
    out.push((format!("{split}.cover"), vec![n, cells], f32_bytes(cover)));
    let g = labels.iter().flat_map(|l| l.global.iter().copied());
    out.push((format!("{split}.global"), vec![n, global], f32_bytes(g)));
    Ok(out)
}

fn items(c: &Collected, frames: usize) -> Items {
    Items {
        frames,
        track: c.track.clone(),
        vqa: c.vqa.clone(),
        texts: c.texts.clone(),
        episodes: c.episodes,
        student_steps: c.student_steps,
        student_err_sum: c.student_err_sum,
    }
}

/// Writes the aggregate under `key` to `dir` (created); the splits' crops
/// are not written (their tokens are).
pub fn save(
    dir: &Path,
    key: &serde_json::Value,
    (data, bank): (&Collected, &FrameBank),
    (val, val_bank): (&Collected, &FrameBank),
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let (tokens, items_path) = paths(dir);
    // A stale items file must not pair with the new tokens.
    if items_path.exists() {
        std::fs::remove_file(&items_path).map_err(io(&items_path))?;
    }
    let mut tensors = split_tensors("data", bank, &data.labels)?;
    tensors.extend(split_tensors("val", val_bank, &val.labels)?);
    let views = tensors
        .iter()
        .map(|(name, shape, bytes)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| bad(&tokens, e))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize_to_file(views, None, &tokens).map_err(|e| bad(&tokens, e))?;
    let file = ItemsFile {
        version: VERSION,
        key: key.clone(),
        data: items(data, bank.len()),
        val: items(val, val_bank.len()),
    };
    let tmp = dir.join("items.json.tmp");
    let w = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(io(&tmp))?);
    serde_json::to_writer(w, &file).map_err(|e| bad(&tmp, e))?;
    std::fs::rename(&tmp, &items_path).map_err(io(&items_path))
}

fn floats(
    st: &safetensors::SafeTensors,
    path: &Path,
    name: &str,
    shape: &[usize],
) -> Result<Vec<f32>> {
    let t = st.tensor(name).map_err(|e| bad(path, e))?;
    if t.dtype() != safetensors::Dtype::F32 || t.shape() != shape {
        return Err(bad(
            path,
            format!(
                "`{name}` is {:?} {:?}, expected F32 {shape:?}",
                t.dtype(),
                t.shape()
            ),
        ));
    }
    Ok(f32_values(t.data()))
}

fn shape_of(st: &safetensors::SafeTensors, path: &Path, name: &str) -> Result<Vec<usize>> {
    Ok(st.tensor(name).map_err(|e| bad(path, e))?.shape().to_vec())
}

fn load_split(
    st: &safetensors::SafeTensors,
    path: &Path,
    split: &str,
    it: Items,
    dtype: DType,
) -> Result<(Collected, FrameBank)> {
    let n = it.frames;
    let mut bank = FrameBank::default();
    for name in ["fine", "coarse"] {
        let full = format!("{split}.{name}");
        let shape = shape_of(st, path, &full)?;
        if shape.len() != 3 || shape[0] != n {
            return Err(bad(
                path,
                format!("`{full}` is {shape:?}, expected {n} frames"),
            ));
        }
        let v = floats(st, path, &full, &shape)?;
        let per = shape[1] * shape[2];
        let frames = (0..n)
            .map(|i| {
                Tensor::from_slice(
                    &v[i * per..(i + 1) * per],
                    (shape[1], shape[2]),
                    &Device::Cpu,
                )?
                .to_dtype(dtype)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        match name {
            "fine" => bank.fine = frames,
            _ => bank.coarse = frames,
        }
    }
    let who_shape = shape_of(st, path, &format!("{split}.who"))?;
    let cells = who_shape.get(1).copied().unwrap_or(0);
    let who = floats(st, path, &format!("{split}.who"), &[n, cells, 4])?;
    let cover = floats(st, path, &format!("{split}.cover"), &[n, cells])?;
    let g_shape = shape_of(st, path, &format!("{split}.global"))?;
    let g = g_shape.get(1).copied().unwrap_or(0);
    let global = floats(st, path, &format!("{split}.global"), &[n, g])?;
    let labels = (0..n)
        .map(|i| FrameLabels {
            cover: cover[i * cells..(i + 1) * cells].to_vec(),
            who: who[i * cells * 4..(i + 1) * cells * 4]
                .chunks_exact(4)
                .map(|c| {
                    (c[0] >= 0.0).then_some(PersonLabel {
                        shirt: c[0] as u8,
                        pants: c[1] as u8,
                        man: c[2] > 0.5,
                        depth: c[3],
                    })
                })
                .collect(),
            global: global[i * g..(i + 1) * g].to_vec(),
        })
        .collect();
    let out_of_range = it
        .track
        .iter()
        .flat_map(|t| t.history.iter().chain([&t.current]))
        .chain(it.vqa.iter().flat_map(|v| v.frames.iter()))
        .any(|&f| f >= n);
    if out_of_range {
        return Err(bad(
            path,
            format!("{split}: a sample names a frame beyond {n}"),
        ));
    }
    let c = Collected {
        crops: Vec::new(),
        labels,
        track: it.track,
        vqa: it.vqa,
        texts: it.texts,
        episodes: it.episodes,
        student_steps: it.student_steps,
        student_err_sum: it.student_err_sum,
        drives: Vec::new(),
    };
    Ok((c, bank))
}

/// Reads the aggregate in `dir` if it was written under `key`: `Ok(None)`
/// when it is missing or its key (or format) differs (logged: the data is
/// collected again), an error when it is unreadable or inconsistent. Tokens
/// come back in `dtype`.
pub fn load(dir: &Path, key: &serde_json::Value, dtype: DType) -> Result<Option<Aggregate>> {
    let (tokens, items_path) = paths(dir);
    if !items_path.exists() || !tokens.exists() {
        return Ok(None);
    }
    let r = std::io::BufReader::new(std::fs::File::open(&items_path).map_err(io(&items_path))?);
    let file: ItemsFile = serde_json::from_reader(r).map_err(|e| bad(&items_path, e))?;
    // Compared as written: serde_json's float parsing does not round-trip
    // every f64 exactly, so the wanted key goes through the same text.
    let wanted: serde_json::Value =
        serde_json::from_str(&key.to_string()).map_err(|e| bad(&items_path, e))?;
    if file.version != VERSION || file.key != wanted {
        tracing::warn!(
            dir = %dir.display(),
            stored = %file.key,
            wanted = %key,
            "the cached aggregate is for other options or another tower; collecting again"
        );
        return Ok(None);
    }
    let bytes = std::fs::read(&tokens).map_err(io(&tokens))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(&tokens, e))?;
    let (data, bank) = load_split(&st, &tokens, "data", file.data, dtype)?;
    let (val, val_bank) = load_split(&st, &tokens, "val", file.val, dtype)?;
    Ok(Some(Aggregate {
        data,
        val,
        bank,
        val_bank,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A split of `n` frames with a person in odd frames' first cell.
    fn split(n: usize, salt: f32) -> (Collected, FrameBank) {
        let mut c = Collected::default();
        let mut bank = FrameBank::default();
        for i in 0..n {
            let v: Vec<f32> = (0..8).map(|k| salt + i as f32 + k as f32 / 8.0).collect();
            bank.fine
                .push(Tensor::from_vec(v.clone(), (4, 2), &Device::Cpu).unwrap());
            bank.coarse
                .push(Tensor::from_vec(v[..2].to_vec(), (1, 2), &Device::Cpu).unwrap());
            let who = (0..4)
                .map(|j| {
                    (j == 0 && i % 2 == 1).then_some(PersonLabel {
                        shirt: 3,
                        pants: i as u8,
                        man: i % 4 == 1,
                        depth: 1.5 + i as f32,
                    })
                })
                .collect();
            c.labels.push(FrameLabels {
                cover: vec![i as f32 / 10.0; 4],
                who,
                global: vec![salt; 3],
            });
        }
        c.track.push(TrackItem {
            history: (0..n - 1).collect(),
            current: n - 1,
            instruction: "Follow the man".into(),
            waypoints: vec![[0.5, -0.25, 0.125]; 2],
        });
        c.vqa.push(VqaItem {
            frames: vec![0, n - 1],
            question: "How many people can you see?".into(),
            answer: "one".into(),
        });
        c.texts.insert("Follow the man".into());
        c.episodes = 2;
        c.student_steps = 5;
        c.student_err_sum = 1.25;
        (c, bank)
    }

    fn same_bank(a: &FrameBank, b: &FrameBank) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a
            .fine
            .iter()
            .zip(&b.fine)
            .chain(a.coarse.iter().zip(&b.coarse))
        {
            assert_eq!(x.dims(), y.dims());
            let (x, y) = (
                x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            );
            assert_eq!(x, y);
        }
    }

    #[test]
    fn round_trip_and_key_mismatch() {
        let dir = std::env::temp_dir().join(format!("trackvla-agg-{}", std::process::id()));
        // 0.4578275 is a float whose f64 text does not parse back exactly.
        let key = serde_json::json!({"seed": 7, "perturb": 0.35f32, "mean": [0.4578275f32], "tower": "abc"});
        let (data, bank) = split(5, 0.0);
        let (val, val_bank) = split(3, 100.0);
        save(&dir, &key, (&data, &bank), (&val, &val_bank)).unwrap();
        let agg = load(&dir, &key, DType::F32)
            .unwrap()
            .expect("same key loads");
        same_bank(&agg.bank, &bank);
        same_bank(&agg.val_bank, &val_bank);
        for (got, want) in [(&agg.data, &data), (&agg.val, &val)] {
            assert!(got.crops.is_empty());
            assert_eq!(got.labels.len(), want.labels.len());
            for (g, w) in got.labels.iter().zip(&want.labels) {
                assert_eq!(g.cover, w.cover);
                assert_eq!(g.global, w.global);
                assert_eq!(g.who, w.who);
            }
            assert_eq!(got.track[0].history, want.track[0].history);
            assert_eq!(got.track[0].current, want.track[0].current);
            assert_eq!(got.track[0].waypoints, want.track[0].waypoints);
            assert_eq!(got.vqa[0].frames, want.vqa[0].frames);
            assert_eq!(got.vqa[0].answer, want.vqa[0].answer);
            assert_eq!(got.texts, want.texts);
            assert_eq!(
                (got.episodes, got.student_steps, got.student_err_sum),
                (want.episodes, want.student_steps, want.student_err_sum)
            );
        }
        let other = serde_json::json!({"seed": 8, "perturb": 0.35f32, "tower": "abc"});
        assert!(load(&dir, &other, DType::F32).unwrap().is_none());
        // Tokens that do not match the items are an error, not a silent load.
        let (short, short_bank) = split(2, 0.0);
        let (tokens, items_path) = paths(&dir);
        let keep = std::fs::read(&items_path).unwrap();
        save(&dir, &key, (&short, &short_bank), (&val, &val_bank)).unwrap();
        std::fs::write(&items_path, keep).unwrap();
        assert!(load(&dir, &key, DType::F32).is_err());
        // A truncated tokens file is an error too.
        let bytes = std::fs::read(&tokens).unwrap();
        std::fs::write(&tokens, &bytes[..bytes.len() / 2]).unwrap();
        assert!(load(&dir, &key, DType::F32).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// `--extra-episodes` caches a split with no held-out frames, and appends
    /// its samples to a loaded aggregate, which has labels but no crops.
    #[test]
    fn an_empty_held_out_split_loads_and_appends_after_the_loaded_frames() {
        let dir = std::env::temp_dir().join(format!("trackvla-agg-extra-{}", std::process::id()));
        let key = serde_json::json!({"extra": true});
        let (data, bank) = split(5, 0.0);
        let empty = (Collected::default(), FrameBank::default());
        save(&dir, &key, (&data, &bank), (&empty.0, &empty.1)).unwrap();
        let mut agg = load(&dir, &key, DType::F32)
            .unwrap()
            .expect("same key loads");
        assert!(agg.val.track.is_empty() && agg.val_bank.is_empty());
        assert!(agg.data.crops.is_empty());
        let (more, _) = split(3, 100.0);
        agg.data.append(more);
        assert_eq!(agg.data.labels.len(), 8);
        let t = &agg.data.track[1];
        assert_eq!((t.history.clone(), t.current), (vec![5, 6], 7));
        assert_eq!(agg.data.vqa[1].frames, vec![5, 7]);
        assert_eq!(agg.data.labels[t.current].global, vec![100.0; 3]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn tower_hash_sees_a_changed_weight_not_the_order() {
        let t = |v: Vec<f32>| Tensor::from_vec(v, 2, &Device::Cpu).unwrap();
        let a = vec![
            ("a".to_string(), t(vec![1.0, 2.0])),
            ("b".to_string(), t(vec![3.0, 4.0])),
        ];
        let b = vec![a[1].clone(), a[0].clone()];
        let c = vec![a[0].clone(), ("b".to_string(), t(vec![3.0, 4.5]))];
        let h = tensors_hash(&a).unwrap();
        assert_eq!(h, tensors_hash(&b).unwrap());
        assert_ne!(h, tensors_hash(&c).unwrap());
    }
}
