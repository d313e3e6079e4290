//! Vision-tower pre-training on simulator frames (issue 5).
//!
//! The paper freezes a CLIP tower that already "knows" people and colours; a
//! seeded random tower does not, and the LLM cannot learn to find the target
//! in 64 random projections from a few ten thousand samples. So before the
//! tower is frozen it is trained with dense supervision the renderer gives for
//! free: for every fine token (the 8×8 grid the LLM sees) whether a person
//! covers it, and for the person covering it the shirt and pants colour,
//! gender and distance. A linear probe reads these from the pooled tokens, so
//! what is learned is linearly available to the projector.

use candle_core::{DType, Module, Tensor, Var, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};

use crate::config::VisionConfig;
use crate::error::{Error, Result};
use crate::model::preprocess::{crop_geometry, Preprocessor};
use crate::model::TrackVla;
use crate::sim::people::{Appearance, Gender, NamedColor};

/// Prefix of the tower's variables in the model's variable map.
pub const TOWER_PREFIX: &str = "model.vision_tower.";

/// What the probe knows about one person seen in a frame.
#[derive(Debug, Clone, Copy)]
pub struct PersonLabel {
    pub shirt: u8,
    pub pants: u8,
    pub man: bool,
    /// Forward distance from the camera, metres.
    pub depth: f32,
}

impl PersonLabel {
    pub fn new(a: &Appearance, depth: f32) -> Self {
        let idx = |c: NamedColor| NamedColor::ALL.iter().position(|x| *x == c).unwrap_or(0) as u8;
        Self {
            shirt: idx(a.shirt),
            pants: idx(a.pants),
            man: a.gender == Gender::Man,
            depth,
        }
    }
}

/// Per fine cell of one frame: person coverage and the dominant person.
#[derive(Debug, Clone)]
pub struct FrameLabels {
    /// Fraction of the cell's pixels showing any person, `fine²` values.
    pub cover: Vec<f32>,
    /// Per cell: the person covering most of it (≥ [`MIN_SHARE`]), if any.
    pub who: Vec<Option<PersonLabel>>,
    /// Frame-level summary every token is trained to carry ([`GLOBAL`]
    /// values): for each shirt colour, each pants colour, and the nearest
    /// person: (seen, bearing in the crop ∈ [−1, 1], ln depth).
    pub global: Vec<f32>,
}

/// Length of [`FrameLabels::global`]: (10 shirt + 10 pants + nearest) × 3.
pub const GLOBAL: usize = (2 * NamedColor::ALL.len() + 1) * 3;

/// Crop pixels a person needs to count as seen in the frame summary.
const MIN_SEEN_PX: u32 = 40;

/// Share of a cell a person must cover for its attributes to be the cell's label.
pub const MIN_SHARE: f32 = 0.08;

/// Cell labels for the `grid`² cells of the centre crop the preprocessor
/// takes from a `w`×`h` frame whose per-pixel person ids are `ids`
/// (0 = none, `i + 1` = `people[i]`).
pub fn frame_labels(
    ids: &[u8],
    w: usize,
    h: usize,
    cfg: &VisionConfig,
    grid: usize,
    people: &[PersonLabel],
) -> FrameLabels {
    let s = cfg.image_size;
    let (nw, nh, left, top) = crop_geometry(w, h, s);
    let (left, top) = (left as f64, top as f64);
    let cell = s / grid.max(1);
    let n = grid * grid;
    let mut counts = vec![[0u32; 256]; n];
    let mut cover = vec![0f32; n];
    // Per person id: visible crop pixels and the sum of their columns.
    let mut seen = [(0u32, 0f64); 256];
    for cy in 0..grid * cell {
        let oy = (((cy as f64 + top + 0.5) * h as f64 / nh as f64) as usize).min(h - 1);
        for cx in 0..grid * cell {
            let ox = (((cx as f64 + left + 0.5) * w as f64 / nw as f64) as usize).min(w - 1);
            let id = ids.get(oy * w + ox).copied().unwrap_or(0);
            if id > 0 {
                let c = (cy / cell) * grid + cx / cell;
                counts[c][id as usize] += 1;
                cover[c] += 1.0;
                seen[id as usize].0 += 1;
                seen[id as usize].1 += cx as f64;
            }
        }
    }
    let area = (cell * cell) as f32;
    let who = counts
        .iter()
        .map(|c| {
            let (best, k) = c
                .iter()
                .enumerate()
                .skip(1)
                .max_by_key(|(_, k)| **k)
                .unwrap_or((0, &0));
            (*k as f32 >= MIN_SHARE * area)
                .then(|| people.get(best - 1).copied())
                .flatten()
        })
        .collect();
    // Frame summary: per colour slot the nearest seen person wearing it.
    let k = NamedColor::ALL.len();
    let mut global = vec![0f32; GLOBAL];
    let mut best = vec![f32::INFINITY; 2 * k + 1];
    let span = (grid * cell).max(1) as f64;
    for (i, p) in people.iter().enumerate() {
        let (px, sx) = seen[(i + 1).min(255)];
        if px < MIN_SEEN_PX {
            continue;
        }
        let bearing = (2.0 * (sx / px as f64 + 0.5) / span - 1.0) as f32;
        for slot in [p.shirt as usize, k + p.pants as usize, 2 * k] {
            if slot < best.len() && p.depth < best[slot] {
                best[slot] = p.depth;
                global[slot * 3..slot * 3 + 3].copy_from_slice(&[
                    1.0,
                    bearing,
                    p.depth.max(0.2).ln(),
                ]);
            }
        }
    }
    FrameLabels {
        cover: cover.into_iter().map(|v| v / area).collect(),
        who,
        global,
    }
}

/// Probe outputs per cell: cover logit, shirt (10), pants (10), man logit,
/// ln depth, and the cell's column and row in [−1, 1]. The position targets
/// make a person's tokens say where they are in their content, so even an
/// LLM whose attention is still uniform (as at the start of training) sees
/// the person's bearing in the mean of the tokens; without them tracking
/// training sits at the marginal for hundreds of steps.
const K: usize = NamedColor::ALL.len();
const OUT: usize = 1 + K + K + 1 + 1 + 2 + GLOBAL;

/// Hyper-parameters of tower pre-training.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PretrainOptions {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
}

/// One logged pre-training step.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PretrainRow {
    pub step: usize,
    pub loss: f32,
    pub cover: f32,
    pub colour: f32,
    /// Share of labelled cells whose shirt and pants colours are both right.
    pub colour_acc: f32,
    /// Frame-summary loss (seen BCE + bearing/depth MSE).
    pub global: f32,
    pub secs: f64,
}

/// The tower's variables (sorted by name).
pub fn tower_vars(model: &TrackVla) -> Result<Vec<(String, Var)>> {
    crate::train::vars_where(model, |k| k.starts_with(TOWER_PREFIX))
}

/// Copies every tower variable of `from` into `to` (same architecture).
pub fn copy_tower(from: &TrackVla, to: &TrackVla) -> Result<()> {
    let dst: std::collections::HashMap<String, Var> = tower_vars(to)?.into_iter().collect();
    for (name, v) in tower_vars(from)? {
        let d = dst
            .get(&name)
            .ok_or_else(|| Error::Invalid(format!("target model has no {name}")))?;
        d.set(v.as_tensor())?;
    }
    Ok(())
}

/// Pixel values `(F, 3, S, S)` of cached centre crops, normalised as the
/// model's preprocessor does.
pub fn crops_to_pixels(crops: &[&image::RgbImage], model: &TrackVla) -> Result<Tensor> {
    let pre = Preprocessor::new(&model.config.vision);
    let px = crops
        .iter()
        .map(|im| pre.normalise(im, model.device()))
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::stack(&px, 0)?)
}

/// Trains the tower of `model` (and a throw-away linear probe) on `crops`
/// with `labels`; returns the log. Stops at `deadline`.
pub fn pretrain_tower(
    model: &TrackVla,
    crops: &[image::RgbImage],
    labels: &[FrameLabels],
    opts: &PretrainOptions,
    deadline: Option<std::time::Instant>,
    mut on_step: impl FnMut(&PretrainRow),
) -> Result<Vec<PretrainRow>> {
    if crops.is_empty() || crops.len() != labels.len() {
        return Err(Error::Invalid(
            "pre-training needs one label set per frame".into(),
        ));
    }
    let cfg = model.config.vision.clone();
    let dev = model.device().clone();
    let c = cfg.hidden_size;
    let probe_map = VarMap::new();
    let vb = VarBuilder::from_varmap(&probe_map, DType::F32, &dev);
    let probe = candle_nn::linear(c, OUT, vb.pp("probe"))?;
    let mut vars: Vec<Var> = tower_vars(model)?.into_iter().map(|(_, v)| v).collect();
    vars.extend(probe_map.all_vars());
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: opts.lr,
            weight_decay: 0.01,
            ..Default::default()
        },
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed ^ 0x7031);
    let t0 = std::time::Instant::now();
    let warm = (opts.steps / 20).max(5);
    let mut log = Vec::new();
    for step in 0..opts.steps {
        if deadline.is_some_and(|d| std::time::Instant::now() >= d) {
            tracing::warn!(step, "pre-training time budget reached; stopping early");
            break;
        }
        let lr = if step < warm {
            opts.lr * (step + 1) as f64 / warm as f64
        } else {
            let p = (step - warm) as f64 / (opts.steps - warm).max(1) as f64;
            opts.lr * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()))
        };
        opt.set_learning_rate(lr);
        let idx: Vec<usize> = (0..opts.batch)
            .map(|_| rng.random_range(0..crops.len()))
            .collect();
        let batch: Vec<&image::RgbImage> = idx.iter().map(|i| &crops[*i]).collect();
        let px = crops_to_pixels(&batch, model)?;
        let fine = model.encode_pixels(px)?.fine; // (B, n, C)
        let (b, n, _) = fine.dims3()?;
        let out = probe.forward(&fine.reshape((b * n, c))?)?; // (B·n, OUT)
        let mut cover = Vec::with_capacity(b * n);
        let mut rows = Vec::new();
        let (mut shirt, mut pants, mut man, mut depth) = (vec![], vec![], vec![], vec![]);
        let mut cell_xy = vec![];
        let g = (n as f64).sqrt().round().max(1.0) as usize;
        for (bi, i) in idx.iter().enumerate() {
            let l = &labels[*i];
            if l.cover.len() != n {
                return Err(Error::Invalid(format!(
                    "labels have {} cells, tokens {n}",
                    l.cover.len()
                )));
            }
            cover.extend_from_slice(&l.cover);
            for (j, w) in l.who.iter().enumerate() {
                if let Some(p) = w {
                    rows.push((bi * n + j) as u32);
                    shirt.push(p.shirt as u32);
                    pants.push(p.pants as u32);
                    man.push(if p.man { 1f32 } else { 0.0 });
                    depth.push(p.depth.max(0.2).ln());
                    let (r, c) = (j / g, j % g);
                    let to_unit = |k: usize| (2.0 * (k as f32 + 0.5) / g as f32) - 1.0;
                    cell_xy.extend([to_unit(c), to_unit(r)]);
                }
            }
        }
        let cov_t = Tensor::from_vec(cover, (b * n,), &dev)?;
        let cov_logit = out.narrow(1, 0, 1)?.squeeze(1)?;
        let cover_loss = bce_logits(&cov_logit, &cov_t)?;
        // Frame summary from every cell: BCE on "seen", MSE on bearing and
        // depth where seen.
        let mut gl = Vec::with_capacity(b * GLOBAL);
        for i in idx.iter() {
            gl.extend_from_slice(&labels[*i].global);
        }
        let slots = GLOBAL / 3;
        let gt = Tensor::from_vec(gl, (b, 1, slots, 3), &dev)?.broadcast_as((b, n, slots, 3))?;
        let gp = out
            .narrow(1, OUT - GLOBAL, GLOBAL)?
            .reshape((b, n, slots, 3))?;
        let seen_t = gt.narrow(3, 0, 1)?.contiguous()?;
        let seen_loss = bce_logits(&gp.narrow(3, 0, 1)?.contiguous()?, &seen_t)?;
        let diff = (gp.narrow(3, 1, 2)? - gt.narrow(3, 1, 2)?)?.broadcast_mul(&seen_t)?;
        let where_loss =
            (diff.sqr()?.sum_all()? / (seen_t.sum_all()?.to_scalar::<f32>()? as f64 * 2.0 + 1.0))?;
        let global_loss = (seen_loss + where_loss)?;
        let mut loss = (cover_loss.clone() + &global_loss)?;
        let (mut colour_v, mut acc) = (0f32, 0f32);
        if !rows.is_empty() {
            let m = rows.len();
            let sel = out.index_select(&Tensor::from_vec(rows, (m,), &dev)?, 0)?;
            let ce = |logits: &Tensor, tgt: Vec<u32>| -> Result<(Tensor, Vec<u32>)> {
                let pred = logits.argmax(D::Minus1)?.to_vec1::<u32>()?;
                let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
                let t = Tensor::from_vec(tgt, (m, 1), &dev)?;
                Ok((logp.gather(&t, 1)?.neg()?.mean_all()?, pred))
            };
            let (ls, ps) = ce(&sel.narrow(1, 1, K)?, shirt.clone())?;
            let (lp, pp) = ce(&sel.narrow(1, 1 + K, K)?, pants.clone())?;
            let lm = bce_logits(
                &sel.narrow(1, 1 + 2 * K, 1)?.squeeze(1)?,
                &Tensor::from_vec(man, (m,), &dev)?,
            )?;
            let d = sel.narrow(1, 2 + 2 * K, 1)?.squeeze(1)?;
            let ld = (d - Tensor::from_vec(depth, (m,), &dev)?)?
                .sqr()?
                .mean_all()?;
            let xy = sel.narrow(1, 3 + 2 * K, 2)?;
            let lxy = (xy - Tensor::from_vec(cell_xy, (m, 2), &dev)?)?
                .sqr()?
                .mean_all()?;
            let colour = (&ls + &lp)?;
            colour_v = colour.to_scalar::<f32>()?;
            acc = (0..m)
                .filter(|k| ps[*k] == shirt[*k] && pp[*k] == pants[*k])
                .count() as f32
                / m as f32;
            loss = (loss + colour + lm + ld + lxy)?;
        }
        opt.backward_step(&loss)?;
        let row = PretrainRow {
            step,
            loss: loss.to_scalar::<f32>()?,
            cover: cover_loss.to_scalar::<f32>()?,
            colour: colour_v,
            colour_acc: acc,
            global: global_loss.to_scalar::<f32>()?,
            secs: t0.elapsed().as_secs_f64(),
        };
        if !row.loss.is_finite() {
            return Err(Error::Invalid(format!(
                "pre-training diverged at step {step}"
            )));
        }
        on_step(&row);
        log.push(row);
    }
    Ok(log)
}

/// Mean binary cross-entropy with soft targets, from logits.
fn bce_logits(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    let relu = logits.relu()?;
    let log1p = ((logits.abs()?.neg()?.exp()? + 1.0)?).log()?;
    Ok(((relu + log1p)? - (logits * target)?)?.mean_all()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrackVlaConfig;

    #[test]
    fn labels_follow_the_preprocessor_crop() {
        let cfg = TrackVlaConfig::preset("tiny").expect("tiny preset").vision;
        let (w, h) = (640usize, 480usize);
        // Person 1 fills original columns 320..400 of the lower half.
        let mut ids = vec![0u8; w * h];
        for y in 240..480 {
            for x in 320..400 {
                ids[y * w + x] = 1;
            }
        }
        let p = PersonLabel {
            shirt: 3,
            pants: 5,
            man: true,
            depth: 2.0,
        };
        let l = frame_labels(&ids, w, h, &cfg, 8, &[p]);
        assert_eq!(l.cover.len(), 64);
        // The 298×224 resize keeps columns from 37: x 320..400 → crop 112..149.
        for r in 0..8 {
            for c in 0..8 {
                let v = l.cover[r * 8 + c];
                let want = match (r >= 4, c) {
                    (true, 4) => 1.0,
                    (true, 5) => 9.2 / 28.0,
                    _ => 0.0,
                };
                assert!(
                    (v - want).abs() < 0.05,
                    "cell ({r},{c}) cover {v}, want {want}"
                );
                let who = l.who[r * 8 + c];
                assert_eq!(who.is_some(), want > MIN_SHARE, "cell ({r},{c})");
                if let Some(q) = who {
                    assert_eq!((q.shirt, q.pants, q.man), (3, 5, true));
                }
            }
        }
    }
}

/// How well the *mean* of a frame's fine tokens tells the nearest person's
/// bearing: ridge regression fitted on `train`, R² on `held_out` (frames
/// where someone is seen). At the start of LLM training the condition is
/// close to that mean, so this predicts whether tracking can start learning.
pub fn mean_token_bearing_r2(
    train: (&crate::train::FrameBank, &[FrameLabels]),
    held_out: (&crate::train::FrameBank, &[FrameLabels]),
) -> Result<f64> {
    let slot = 2 * NamedColor::ALL.len() * 3;
    let rows = |bank: &crate::train::FrameBank,
                labels: &[FrameLabels]|
     -> Result<(Vec<Vec<f64>>, Vec<f64>)> {
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for (f, l) in bank.fine.iter().zip(labels) {
            if l.global.get(slot).copied().unwrap_or(0.0) < 0.5 {
                continue;
            }
            let m: Vec<f32> = f.to_dtype(DType::F32)?.mean(0)?.to_vec1()?;
            let mut x: Vec<f64> = m.into_iter().map(f64::from).collect();
            x.push(1.0);
            xs.push(x);
            ys.push(l.global[slot + 1] as f64);
        }
        Ok((xs, ys))
    };
    let (xt, yt) = rows(train.0, train.1)?;
    let (xv, yv) = rows(held_out.0, held_out.1)?;
    if xt.is_empty() || xv.is_empty() {
        return Ok(0.0);
    }
    let d = xt[0].len();
    let mut a = nalgebra::DMatrix::<f64>::zeros(d, d);
    let mut b = nalgebra::DVector::<f64>::zeros(d);
    for (x, y) in xt.iter().zip(&yt) {
        for i in 0..d {
            b[i] += x[i] * y;
            for j in 0..d {
                a[(i, j)] += x[i] * x[j];
            }
        }
    }
    for i in 0..d {
        a[(i, i)] += 1e-3 * xt.len() as f64;
    }
    let w = a
        .lu()
        .solve(&b)
        .ok_or_else(|| Error::Invalid("singular ridge system".into()))?;
    let mean = yv.iter().sum::<f64>() / yv.len() as f64;
    let (mut ss_res, mut ss_tot) = (0.0, 0.0);
    for (x, y) in xv.iter().zip(&yv) {
        let p: f64 = x.iter().zip(w.iter()).map(|(a, b)| a * b).sum();
        ss_res += (y - p).powi(2);
        ss_tot += (y - mean).powi(2);
    }
    Ok(1.0 - ss_res / ss_tot.max(1e-12))
}

#[cfg(test)]
mod probe_tests {
    use super::*;

    fn frames(n: usize, signal: bool) -> (crate::train::FrameBank, Vec<FrameLabels>) {
        let mut bank = crate::train::FrameBank::default();
        let mut labels = Vec::new();
        let slot = 2 * NamedColor::ALL.len() * 3;
        for i in 0..n {
            let bearing = ((i * 37) % 101) as f32 / 50.0 - 1.0;
            let noise = ((i * 53) % 17) as f32 / 17.0;
            let v: Vec<f32> = (0..4 * 6)
                .map(|k| {
                    let d = (k % 6) as f32;
                    if signal {
                        bearing * (d + 1.0) + 0.05 * noise
                    } else {
                        ((i * 31 + k * 7) % 13) as f32 / 13.0
                    }
                })
                .collect();
            bank.fine
                .push(Tensor::from_vec(v, (4, 6), &candle_core::Device::Cpu).unwrap());
            bank.coarse
                .push(Tensor::zeros((1, 6), DType::F32, &candle_core::Device::Cpu).unwrap());
            let mut global = vec![0f32; GLOBAL];
            global[slot] = 1.0;
            global[slot + 1] = bearing;
            labels.push(FrameLabels {
                cover: vec![0.0; 4],
                who: vec![None; 4],
                global,
            });
        }
        (bank, labels)
    }

    #[test]
    fn bearing_r2_sees_a_linear_signal_and_no_signal() {
        let (tb, tl) = frames(80, true);
        let (vb, vl) = frames(40, true);
        let r2 = mean_token_bearing_r2((&tb, &tl), (&vb, &vl)).unwrap();
        assert!(r2 > 0.95, "linear signal: R² {r2}");
        let (tb, tl) = frames(80, false);
        let (vb, vl) = frames(40, false);
        let r2 = mean_token_bearing_r2((&tb, &tl), (&vb, &vl)).unwrap();
        assert!(r2 < 0.5, "no signal: R² {r2}");
    }
}
