//! Vision-tower pre-training on simulator frames.
//!
//! The paper freezes a CLIP tower that already "knows" people and colours; a
//! seeded random tower does not, and the LLM cannot learn to find the target
//! in 64 random projections from a few ten thousand samples. So before the
//! tower is frozen it is trained with dense supervision the renderer gives for
//! free: every pooled fine token (the 8×8 grid the LLM sees) is regressed onto
//! a target token ([`cell_targets`]): local channels that are zero where no
//! person is and, where one is, say how much of the cell they cover, where the
//! cell is, and the person's shirt and pants colour, gender and distance; and
//! frame channels, the same in every cell, with each colour's and the nearest
//! person's bearing and distance. Scene appearance (walls, floors, light) is
//! trained out of the tokens: in the first runs it dominated the mean of the
//! tokens and the LLM never found the person.

use candle_core::{DType, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::{Rng, SeedableRng};

use crate::config::VisionConfig;
use crate::error::{Error, Result};
use crate::model::preprocess::{crop_geometry, Preprocessor};
use crate::model::TrackVla;
use crate::sim::people::{Appearance, Gender, NamedColor};

/// Prefix of the tower's variables in the model's variable map.
pub const TOWER_PREFIX: &str = "model.vision_tower.";

/// What the labels say about one person seen in a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PersonLabel {
    pub shirt: u8,
    pub pants: u8,
    pub man: bool,
    /// Forward distance from the camera, metres.
    pub depth: f32,
}

impl PersonLabel {
    /// Whether two labels are the same person: every cell a person covers
    /// carries the same label (appearance and depth).
    pub fn same(&self, other: &PersonLabel) -> bool {
        (self.shirt, self.pants, self.man, self.depth.to_bits())
            == (other.shirt, other.pants, other.man, other.depth.to_bits())
    }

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
    /// Frame-level summary, the ground truth of [`nearest_r2`] ([`GLOBAL`]
    /// values): for each shirt colour, each pants colour, and the nearest
    /// person: (seen, bearing in the crop ∈ [−1, 1], ln depth).
    pub global: Vec<f32>,
}

impl FrameLabels {
    /// Distinct people covering at least one cell: frames with two or more
    /// are the ones where the instruction, not "the nearest person", decides
    /// whom to follow. A person is its label (appearance and depth), which
    /// every cell it covers shares.
    pub fn people_in_view(&self) -> usize {
        self.people().len()
    }

    /// The distinct people covering at least one cell, in cell order.
    pub fn people(&self) -> Vec<PersonLabel> {
        let mut seen: Vec<PersonLabel> = Vec::new();
        for p in self.who.iter().flatten() {
            if !seen.iter().any(|q| q.same(p)) {
                seen.push(*p);
            }
        }
        seen
    }
}

/// Offset in [`FrameLabels::global`] of the nearest person's (seen, bearing,
/// ln depth), after the per-shirt and per-pants slots.
pub const NEAREST: usize = 2 * NamedColor::ALL.len() * 3;

/// Length of [`FrameLabels::global`]: (10 shirt + 10 pants + nearest) × 3.
pub const GLOBAL: usize = (2 * NamedColor::ALL.len() + 1) * 3;

/// Crop pixels a person needs to count as seen in the frame summary.
const MIN_SEEN_PX: u32 = 40;

/// Extra weight of the cells showing a person in the local channels' loss.
pub const PERSON_WEIGHT: f32 = 8.0;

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

const K: usize = NamedColor::ALL.len();
const T_COVER: usize = 0;
const T_SHIRT: usize = 5;
const T_PANTS: usize = T_SHIRT + K;
/// First channel of the frame summary in the tower's target token.
pub const T_GLOBAL: usize = T_PANTS + K;
/// Channels of the target token that carry labels.
pub const TARGET_DIMS: usize = T_GLOBAL + GLOBAL;

/// Layout of the pooled fine token the tower is trained to emit (the first
/// [`TARGET_DIMS`] channels; every other channel is trained to zero):
///
/// - *local* channels, scaled by the cell's person coverage (zero where no
///   person is): cover, column, row, ln depth, man, shirt and pants one-hot;
/// - *frame* channels, the same in every cell: the frame summary
///   ([`FrameLabels::global`]: per shirt colour, per pants colour and for the
///   nearest person, seen / bearing / ln depth).
///
/// The frame channels are there because at the start of LLM training the
/// last token's attention is nearly uniform over ≈ 280 tokens: a signal that
/// lives in the few tokens a person covers is diluted fifty-fold (with
/// *perfect* local tokens tracking does not leave the constant plan in 500
/// steps), one present in every token is learned at once. Scene
/// appearance is trained out of the tokens for the same reason.
///
/// Returns the targets `(n, c)` of one frame's `n` fine cells, row-major over
/// the `g × g` grid (all zero if `c` < [`TARGET_DIMS`]).
pub fn cell_targets(l: &FrameLabels, c: usize) -> Vec<f32> {
    let n = l.cover.len();
    let g = (n as f64).sqrt().round().max(1.0) as usize;
    let mut t = vec![0f32; n * c];
    if c < TARGET_DIMS {
        return t;
    }
    // Frame channels: bearing as is, ln depth centred, zero where unseen.
    let mut frame = [0f32; GLOBAL];
    for (k, v) in l.global.chunks(3).enumerate().take(GLOBAL / 3) {
        if v.first().copied().unwrap_or(0.0) > 0.5 && v.len() == 3 {
            frame[3 * k..3 * k + 3].copy_from_slice(&[1.0, v[1], v[2] - 1.0]);
        }
    }
    let to_unit = |k: usize| (2.0 * (k as f32 + 0.5) / g as f32) - 1.0;
    for j in 0..n {
        let row = &mut t[j * c..(j + 1) * c];
        row[T_GLOBAL..T_GLOBAL + GLOBAL].copy_from_slice(&frame);
        let cov = l.cover[j];
        if cov <= 0.0 {
            continue;
        }
        let (cx, cy) = (to_unit(j % g), to_unit(j / g));
        row[T_COVER] = cov;
        row[1] = cov * cx;
        row[2] = cov * cy;
        if let Some(p) = l.who.get(j).copied().flatten() {
            row[3] = cov * (p.depth.max(0.2).ln() - 1.0);
            row[4] = if p.man { cov } else { 0.0 };
            row[T_SHIRT + p.shirt as usize % K] = cov;
            row[T_PANTS + p.pants as usize % K] = cov;
        }
    }
    t
}

/// Hyper-parameters of tower pre-training.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PretrainOptions {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    /// Brightness augmentation: each drawn frame's pixels are scaled by a
    /// gain drawn from [1 − j, 1 + j] (0: none). The simulator's light varies
    /// by room and distance, and cloth colours are named under any light.
    pub gain_jitter: f32,
    /// Stop after this many steps, the schedule still spanning `steps`:
    /// replays exactly a run that its time budget stopped.
    pub stop_after: Option<usize>,
    /// Weight of the ln-depth channels' squared error (the cell's and every
    /// frame-summary slot's) against the other label channels' 1: the depth
    /// is a few channels of [`TARGET_DIMS`] and varies little, so at 1 the
    /// tower learns it last.
    pub depth_weight: f32,
}

impl Default for PretrainOptions {
    /// `trackvla pretrain-tower`'s defaults, without the brightness
    /// augmentation and the depth weighed as any channel.
    fn default() -> Self {
        PretrainOptions {
            steps: 2000,
            batch: 8,
            lr: 1e-3,
            seed: 0,
            gain_jitter: 0.0,
            stop_after: None,
            depth_weight: 1.0,
        }
    }
}

/// Per-channel weights of the label channels' squared error in tower
/// pre-training: `depth_weight` on the ln-depth channels of
/// [`cell_targets`], 1 elsewhere.
pub fn label_channel_weights(depth_weight: f32) -> Vec<f32> {
    let mut w = vec![1f32; TARGET_DIMS];
    w[3] = depth_weight;
    for k in 0..GLOBAL / 3 {
        w[T_GLOBAL + 3 * k + 2] = depth_weight;
    }
    w
}

/// One logged pre-training step.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PretrainRow {
    pub step: usize,
    /// 4 × label-channel MSE (the depth channels weighed by
    /// [`PretrainOptions::depth_weight`]) + zero-channel MSE.
    pub loss: f32,
    /// MSE of the coverage channel.
    pub cover: f32,
    /// MSE of the shirt and pants one-hot channels.
    pub colour: f32,
    /// Share of mostly covered cells whose shirt and pants colours (arg-max
    /// of the one-hot channels) are both right.
    pub colour_acc: f32,
    /// MSE of the frame-summary channels.
    pub frame: f32,
    /// MSE of the channels trained to zero.
    pub rest: f32,
    pub secs: f64,
}

/// The tower's variables (sorted by name).
pub fn tower_vars(model: &TrackVla) -> Result<Vec<(String, Var)>> {
    crate::train::vars_where(model, |k| k.starts_with(TOWER_PREFIX))
}

/// Copies every tower variable of `from` into `to` (same architecture).
pub fn copy_tower(from: &TrackVla, to: &TrackVla) -> Result<()> {
    let source: std::collections::HashMap<String, Tensor> = tower_vars(from)?
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    set_vars(&tower_vars(to)?, &source, true, "the source model")?;
    Ok(())
}

/// Sets every tower variable of `to` from the tensors of the same name in a
/// checkpoint file (a tower pre-trained by another run, reused frozen).
pub fn load_tower(file: &std::path::Path, to: &TrackVla) -> Result<usize> {
    load_vars(file, &tower_vars(to)?, true)
}

/// Sets `vars` from the tensors of the same name and shape in a checkpoint
/// file; returns how many were set. `strict`: a missing or reshaped tensor
/// is an error (else it is skipped, e.g. a vocabulary of another size).
pub fn load_vars(file: &std::path::Path, vars: &[(String, Var)], strict: bool) -> Result<usize> {
    let stored = candle_core::safetensors::load(file, &candle_core::Device::Cpu)?;
    set_vars(vars, &stored, strict, &file.display().to_string())
}

/// Sets `vars` from the tensors of the same name and shape in `source`
/// (named `origin` in errors); returns how many were set. `strict`: a
/// missing or reshaped tensor is an error, else it is skipped.
fn set_vars(
    vars: &[(String, Var)],
    source: &std::collections::HashMap<String, Tensor>,
    strict: bool,
    origin: &str,
) -> Result<usize> {
    let mut set = 0;
    for (name, v) in vars {
        let t = match source.get(name) {
            Some(t) if t.dims() == v.dims() => t,
            Some(t) if strict => {
                return Err(Error::Invalid(format!(
                    "{name}: {:?} in {origin} but {:?} in the model",
                    t.dims(),
                    v.dims()
                )))
            }
            None if strict => return Err(Error::Invalid(format!("{origin} has no {name}"))),
            _ => continue,
        };
        v.set(&t.to_device(v.device())?.to_dtype(v.dtype())?)?;
        set += 1;
    }
    Ok(set)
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

/// Trains the tower of `model` on `crops` towards [`cell_targets`] of
/// `labels`; returns the log. Stops at `deadline`.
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
    if c < TARGET_DIMS {
        return Err(Error::Invalid(format!(
            "tower width {c} is below the {TARGET_DIMS} target channels"
        )));
    }
    let vars: Vec<Var> = tower_vars(model)?.into_iter().map(|(_, v)| v).collect();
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
    // The depth weight's (1, 1, C) factor on the squared error, built once.
    let channel_weights = if opts.depth_weight != 1.0 {
        let mut cw = label_channel_weights(opts.depth_weight);
        cw.resize(c, 1.0);
        Some(Tensor::from_vec(cw, (1, 1, c), &dev)?)
    } else {
        None
    };
    for step in 0..opts.steps.min(opts.stop_after.unwrap_or(usize::MAX)) {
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
        let px = if opts.gain_jitter > 0.0 {
            let lit: Vec<image::RgbImage> = idx
                .iter()
                .map(|i| {
                    let g = 1.0 + opts.gain_jitter * rng.random_range(-1.0f32..=1.0);
                    scale_brightness(&crops[*i], g)
                })
                .collect();
            crops_to_pixels(&lit.iter().collect::<Vec<_>>(), model)?
        } else {
            let batch: Vec<&image::RgbImage> = idx.iter().map(|i| &crops[*i]).collect();
            crops_to_pixels(&batch, model)?
        };
        let fine = model.encode_pixels(px)?.fine; // (B, n, C)
        let (b, n, _) = fine.dims3()?;
        let mut tgt = Vec::with_capacity(b * n * c);
        let mut cells = Vec::new(); // (row in B·n, shirt, pants) of labelled cells
        for (bi, i) in idx.iter().enumerate() {
            let l = &labels[*i];
            if l.cover.len() != n {
                return Err(Error::Invalid(format!(
                    "labels have {} cells, tokens {n}",
                    l.cover.len()
                )));
            }
            tgt.extend(cell_targets(l, c));
            for (j, w) in l.who.iter().enumerate() {
                if let (Some(p), true) = (w, l.cover[j] >= 0.5) {
                    cells.push((bi * n + j, p.shirt as usize, p.pants as usize));
                }
            }
        }
        let tgt = Tensor::from_vec(tgt, (b, n, c), &dev)?;
        let sq = (&fine - &tgt)?.sqr()?;
        let sq = match &channel_weights {
            Some(cw) => sq.broadcast_mul(cw)?,
            None => sq,
        };
        // Label channels ×4: the mean over all of them would otherwise let the
        // frame channels' easy zeros (unseen colours) hide the person channels.
        // Person cells ×(1 + PERSON_WEIGHT) in the local channels: people cover a few
        // percent of the cells, so the all-zero answer would otherwise be nearly optimal.
        let w: Vec<f32> = idx
            .iter()
            .flat_map(|i| labels[*i].cover.iter())
            .map(|&cv| if cv > 0.0 { 1.0 + PERSON_WEIGHT } else { 1.0 })
            .collect();
        let w = Tensor::from_vec(w, (b, n, 1), &dev)?;
        let local = sq.narrow(2, 0, T_GLOBAL)?.broadcast_mul(&w)?.sum_all()?;
        let frame = sq.narrow(2, T_GLOBAL, TARGET_DIMS - T_GLOBAL)?.sum_all()?;
        let label_loss = ((local + frame)? / (b * n * TARGET_DIMS) as f64)?;
        let rest_loss = if c > TARGET_DIMS {
            sq.narrow(2, TARGET_DIMS, c - TARGET_DIMS)?.mean_all()?
        } else {
            Tensor::zeros((), DType::F32, &dev)?
        };
        let cover_loss = sq.narrow(2, T_COVER, 1)?.mean_all()?;
        let colour_loss = sq.narrow(2, T_SHIRT, 2 * K)?.mean_all()?;
        let frame_loss = sq.narrow(2, T_GLOBAL, GLOBAL)?.mean_all()?;
        let loss = ((&label_loss * 4.0)? + &rest_loss)?;
        let mut acc = 0f32;
        if !cells.is_empty() {
            let flat: Vec<f32> = fine
                .narrow(2, T_SHIRT, 2 * K)?
                .contiguous()?
                .flatten_all()?
                .to_vec1()?;
            acc = cells
                .iter()
                .filter(|(r, s, p)| {
                    let v = &flat[r * 2 * K..(r + 1) * 2 * K];
                    argmax(&v[..K]) == *s && argmax(&v[K..]) == *p
                })
                .count() as f32
                / cells.len() as f32;
        }
        opt.backward_step(&loss)?;
        let row = PretrainRow {
            step,
            loss: loss.to_scalar::<f32>()?,
            cover: cover_loss.to_scalar::<f32>()?,
            colour: colour_loss.to_scalar::<f32>()?,
            colour_acc: acc,
            frame: frame_loss.to_scalar::<f32>()?,
            rest: rest_loss.to_scalar::<f32>()?,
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

/// `im` with every channel scaled by `gain` (saturating at 255).
pub fn scale_brightness(im: &image::RgbImage, gain: f32) -> image::RgbImage {
    let mut out = im.clone();
    for v in out.iter_mut() {
        *v = (*v as f32 * gain).round().clamp(0.0, 255.0) as u8;
    }
    out
}

/// Index of the largest value (0 for an empty slice).
fn argmax(v: &[f32]) -> usize {
    v.iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(k, _)| k)
}

/// Share of well-covered cells (cover ≥ 0.5) whose shirt and pants channels
/// both peak at the covering person's colours, over every frame of `bank`:
/// the held-out check of the tower's local channels.
pub fn cell_colour_acc(bank: &crate::train::FrameBank, labels: &[FrameLabels]) -> Result<f64> {
    let (mut hit, mut total) = (0usize, 0usize);
    for (i, l) in labels.iter().enumerate().take(bank.len()) {
        let t = bank
            .tokens(i)?
            .fine
            .to_dtype(DType::F32)?
            .to_vec2::<f32>()?;
        for (j, w) in l.who.iter().enumerate() {
            if let (Some(p), true, Some(row)) = (w, l.cover[j] >= 0.5, t.get(j)) {
                if row.len() < T_PANTS + K {
                    continue;
                }
                total += 1;
                let shirt = argmax(&row[T_SHIRT..T_SHIRT + K]);
                let pants = argmax(&row[T_PANTS..T_PANTS + K]);
                if shirt == p.shirt as usize && pants == p.pants as usize {
                    hit += 1;
                }
            }
        }
    }
    Ok(hit as f64 / total.max(1) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrackVlaConfig;

    /// Labels of a `w`×`h` frame where one person (shirt 3, pants 5, 2 m away)
    /// covers the pixel rectangle `ys` × `xs`.
    fn one_person(
        (w, h): (usize, usize),
        ys: std::ops::Range<usize>,
        xs: std::ops::Range<usize>,
        man: bool,
    ) -> FrameLabels {
        let cfg = TrackVlaConfig::preset("tiny").expect("tiny preset").vision;
        let mut ids = vec![0u8; w * h];
        for y in ys {
            for x in xs.clone() {
                ids[y * w + x] = 1;
            }
        }
        let p = PersonLabel {
            shirt: 3,
            pants: 5,
            man,
            depth: 2.0,
        };
        frame_labels(&ids, w, h, &cfg, 8, &[p])
    }

    /// The depth weight falls on exactly the channels that carry the depth:
    /// those where the targets of one frame change when only the person's
    /// distance does.
    #[test]
    fn depth_weight_falls_on_the_depth_channels() {
        let near = one_person((640, 480), 200..400, 300..360, true);
        let mut far = near.clone();
        for p in far.who.iter_mut().flatten() {
            p.depth = 4.0;
        }
        for v in far.global.chunks_mut(3) {
            if v[0] > 0.5 {
                v[2] = 4f32.ln();
            }
        }
        let (a, b) = (
            cell_targets(&near, TARGET_DIMS),
            cell_targets(&far, TARGET_DIMS),
        );
        let mut changed = [false; TARGET_DIMS];
        for (k, (x, y)) in a.iter().zip(&b).enumerate() {
            if x != y {
                changed[k % TARGET_DIMS] = true;
            }
        }
        let w = label_channel_weights(8.0);
        // The person's shirt, pants and nearest slots plus the cell channel.
        assert_eq!(changed.iter().filter(|c| **c).count(), 4);
        for k in 0..TARGET_DIMS {
            if changed[k] {
                assert_eq!(w[k], 8.0, "channel {k} carries the depth");
            }
        }
        assert_eq!(w.iter().filter(|v| **v == 8.0).count(), 1 + GLOBAL / 3);
        assert!(label_channel_weights(1.0).iter().all(|v| *v == 1.0));
    }

    #[test]
    fn brightness_scales_every_channel_and_saturates() {
        let im =
            image::RgbImage::from_fn(3, 2, |x, y| image::Rgb([10 * x as u8, 100, 200 + y as u8]));
        let dark = scale_brightness(&im, 0.5);
        let bright = scale_brightness(&im, 1.5);
        assert_eq!(dark.get_pixel(2, 1).0, [10, 50, 101]);
        assert_eq!(bright.get_pixel(2, 1).0, [30, 150, 255]);
        assert_eq!(scale_brightness(&im, 1.0), im);
    }

    #[test]
    fn targets_are_zero_off_people_and_carry_the_frame_summary_everywhere() {
        // Person 1 fills the left quarter's lower half: cells (4..8, 0..2).
        let l = one_person((224, 224), 112..224, 0..56, false);
        let c = TARGET_DIMS + 4;
        let t = cell_targets(&l, c);
        let nearest = T_GLOBAL + NEAREST;
        // Bearing of the person's pixel columns 0..56 of 224: mean 28 → −0.75.
        let want = [1.0, -0.75, 2f32.ln() - 1.0];
        for j in 0..64 {
            let row = &t[j * c..(j + 1) * c];
            let person = j / 8 >= 4 && j % 8 < 2;
            assert_eq!(
                row[T_COVER] > 0.99,
                person,
                "cell {j} cover {}",
                row[T_COVER]
            );
            assert_eq!(row[T_SHIRT + 3] > 0.99, person, "cell {j}");
            assert_eq!(row[T_PANTS + 5] > 0.99, person, "cell {j}");
            if !person {
                assert!(row[..T_GLOBAL].iter().all(|v| *v == 0.0), "cell {j}");
            }
            for (k, v) in want.iter().enumerate() {
                assert!(
                    (row[nearest + k] - v).abs() < 0.02,
                    "cell {j}: {:?}",
                    &row[nearest..nearest + 3]
                );
            }
            // The shirt slot sees the same person; an unworn colour is all zero.
            assert!((row[T_GLOBAL + 3 * 3 + 1] + 0.75).abs() < 0.02);
            assert!(row[T_GLOBAL..T_GLOBAL + 3].iter().all(|v| *v == 0.0));
            assert!(row[TARGET_DIMS..].iter().all(|v| *v == 0.0));
        }
        // Too narrow a tower gets no targets rather than a panic.
        assert!(cell_targets(&l, TARGET_DIMS - 1).iter().all(|v| *v == 0.0));
    }

    #[test]
    fn colour_accuracy_scores_the_cells_a_person_covers() {
        let l = one_person((224, 224), 112..224, 0..56, false);
        let c = TARGET_DIMS;
        let perfect =
            Tensor::from_vec(cell_targets(&l, c), (64, c), &candle_core::Device::Cpu).unwrap();
        let bank = |fine: Tensor| crate::train::FrameBank {
            coarse: vec![Tensor::zeros((4, c), DType::F32, &candle_core::Device::Cpu).unwrap()],
            fine: vec![fine],
        };
        let acc = cell_colour_acc(&bank(perfect.clone()), std::slice::from_ref(&l)).unwrap();
        assert_eq!(acc, 1.0);
        // Shirt channel 3 → 4 everywhere: every covered cell has the wrong shirt.
        let mut v = perfect.to_vec2::<f32>().unwrap();
        for row in &mut v {
            row.swap(T_SHIRT + 3, T_SHIRT + 4);
        }
        let wrong = Tensor::new(v, &candle_core::Device::Cpu).unwrap();
        let acc = cell_colour_acc(&bank(wrong), std::slice::from_ref(&l)).unwrap();
        assert_eq!(acc, 0.0);
    }

    #[test]
    fn labels_follow_the_preprocessor_crop() {
        // Person 1 fills original columns 320..400 of the lower half.
        let l = one_person((640, 480), 240..480, 320..400, true);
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

    #[test]
    fn people_in_view_counts_look_alikes_apart_and_ignores_slivers() {
        let cfg = TrackVlaConfig::preset("tiny").expect("tiny preset").vision;
        let (w, h) = (640, 480);
        let p = |depth| PersonLabel {
            shirt: 3,
            pants: 5,
            man: true,
            depth,
        };
        // Two look-alikes (AT's distractor) at different depths, a third
        // person 2 pixels wide (below a cell's share), nobody else.
        let mut ids = vec![0u8; w * h];
        for y in 240..480 {
            for x in 100..180 {
                ids[y * w + x] = 1;
            }
            for x in 420..500 {
                ids[y * w + x] = 2;
            }
            for x in 300..302 {
                ids[y * w + x] = 3;
            }
        }
        let people = [p(2.0), p(3.5), PersonLabel { shirt: 1, ..p(1.0) }];
        let l = frame_labels(&ids, w, h, &cfg, 8, &people);
        assert_eq!(l.people_in_view(), 2);
        assert_eq!(
            one_person((w, h), 240..480, 320..400, true).people_in_view(),
            1
        );
        let empty = frame_labels(&vec![0u8; w * h], w, h, &cfg, 8, &people);
        assert_eq!(empty.people_in_view(), 0);
    }
}

/// Which of the nearest person's frame-summary values a read-out predicts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NearestValue {
    /// Bearing in the crop ∈ [−1, 1]: where to steer.
    Bearing,
    /// ln depth: how fast to follow, and which of two look-alikes is the nearer.
    LnDepth,
}

impl NearestValue {
    /// Offset of the value within the nearest person's (seen, bearing, ln depth).
    fn offset(self) -> usize {
        match self {
            NearestValue::Bearing => 1,
            NearestValue::LnDepth => 2,
        }
    }
}

/// The mean of each frame's fine tokens: the features of [`nearest_r2`]. At
/// the start of LLM training the condition is close to that mean, so how
/// well it tells the nearest person's bearing predicts whether tracking can
/// start learning.
pub fn mean_tokens(bank: &crate::train::FrameBank) -> Result<Vec<Vec<f32>>> {
    bank.fine
        .iter()
        .map(|f| Ok(f.to_dtype(DType::F32)?.mean(0)?.to_vec1()?))
        .collect()
}

/// [`mean_tokens`] of a perfect tower: the mean of each frame's
/// [`cell_targets`] of width `c`. The ceiling the trained tower is judged by.
pub fn perfect_mean_tokens(labels: &[FrameLabels], c: usize) -> Vec<Vec<f32>> {
    labels
        .iter()
        .map(|l| {
            let t = cell_targets(l, c);
            let n = l.cover.len();
            (0..c)
                .map(|k| (0..n).map(|j| t[j * c + k]).sum::<f32>() / n.max(1) as f32)
                .collect()
        })
        .collect()
}

/// Ridge regression from per-frame feature vectors to one of the nearest
/// person's values (frames where someone is seen): fitted on `train`, R² on
/// `held_out`.
pub fn nearest_r2(
    train: (&[Vec<f32>], &[FrameLabels]),
    held_out: (&[Vec<f32>], &[FrameLabels]),
    what: NearestValue,
) -> Result<f64> {
    let slot = NEAREST;
    let rows = |feats: &[Vec<f32>], labels: &[FrameLabels]| -> (Vec<Vec<f64>>, Vec<f64>) {
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for (m, l) in feats.iter().zip(labels) {
            if l.global.get(slot).copied().unwrap_or(0.0) < 0.5 {
                continue;
            }
            let Some(y) = l.global.get(slot + what.offset()) else {
                continue;
            };
            let mut x: Vec<f64> = m.iter().copied().map(f64::from).collect();
            x.push(1.0);
            xs.push(x);
            ys.push(*y as f64);
        }
        (xs, ys)
    };
    let (xt, yt) = rows(train.0, train.1);
    let (xv, yv) = rows(held_out.0, held_out.1);
    ridge_r2((&xt, &yt), (&xv, &yv), 1e-3)
}

/// Ridge weights (penalty `penalty` per sample) fitting `y` from the rows `x`
/// (which should end with a constant 1 for the intercept).
pub fn ridge_fit(x: &[Vec<f64>], y: &[f64], penalty: f64) -> Result<Vec<f64>> {
    let d = x.first().map_or(0, |r| r.len());
    let mut a = nalgebra::DMatrix::<f64>::zeros(d, d);
    let mut b = nalgebra::DVector::<f64>::zeros(d);
    for (r, t) in x.iter().zip(y) {
        for i in 0..d {
            b[i] += r[i] * t;
            for j in 0..d {
                a[(i, j)] += r[i] * r[j];
            }
        }
    }
    for i in 0..d {
        a[(i, i)] += penalty * x.len() as f64;
    }
    let w = a
        .lu()
        .solve(&b)
        .ok_or_else(|| Error::Invalid("singular ridge system".into()))?;
    Ok(w.iter().copied().collect())
}

/// Ridge regression (penalty `penalty` per sample) fitted on `train`, R² on
/// `held_out`; rows should end with a constant 1 for the intercept. 0 when
/// either set is empty.
pub fn ridge_r2(
    train: (&[Vec<f64>], &[f64]),
    held_out: (&[Vec<f64>], &[f64]),
    penalty: f64,
) -> Result<f64> {
    let ((xt, yt), (xv, yv)) = (train, held_out);
    if xt.is_empty() || xv.is_empty() {
        return Ok(0.0);
    }
    let w = ridge_fit(xt, yt, penalty)?;
    let mean = yv.iter().sum::<f64>() / yv.len() as f64;
    let (mut ss_res, mut ss_tot) = (0.0, 0.0);
    for (x, y) in xv.iter().zip(yv) {
        let p: f64 = x.iter().zip(w.iter()).map(|(a, b)| a * b).sum();
        ss_res += (y - p).powi(2);
        ss_tot += (y - mean).powi(2);
    }
    Ok(1.0 - ss_res / ss_tot.max(1e-12))
}

#[cfg(test)]
mod bearing_tests {
    use super::*;

    fn frames(n: usize, signal: bool) -> (crate::train::FrameBank, Vec<FrameLabels>) {
        let mut bank = crate::train::FrameBank::default();
        let mut labels = Vec::new();
        let slot = NEAREST;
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
            // A ln depth the features do not carry.
            global[slot + 2] = ((i * 29) % 23) as f32 / 23.0;
            labels.push(FrameLabels {
                cover: vec![0.0; 4],
                who: vec![None; 4],
                global,
            });
        }
        (bank, labels)
    }

    /// The bearing's R² from the mean fine token of `n_fit` and `n_held`
    /// frames (with or without the signal in their tokens).
    fn bearing_r2(n_fit: usize, n_held: usize, signal: bool) -> f64 {
        let (tb, tl) = frames(n_fit, signal);
        let (vb, vl) = frames(n_held, signal);
        let (ft, fv) = (mean_tokens(&tb).unwrap(), mean_tokens(&vb).unwrap());
        nearest_r2((&ft, &tl), (&fv, &vl), NearestValue::Bearing).unwrap()
    }

    #[test]
    fn bearing_r2_sees_a_linear_signal_and_no_signal() {
        let r2 = bearing_r2(80, 40, true);
        assert!(r2 > 0.95, "linear signal: R² {r2}");
        let r2 = bearing_r2(80, 40, false);
        assert!(r2 < 0.5, "no signal: R² {r2}");
    }

    /// The depth read-out reads the depth slot: features that carry only the
    /// bearing tell the bearing and not the depth.
    #[test]
    fn depth_r2_reads_the_depth_slot() {
        let (tb, tl) = frames(80, true);
        let (vb, vl) = frames(40, true);
        let (ft, fv) = (mean_tokens(&tb).unwrap(), mean_tokens(&vb).unwrap());
        let bearing = nearest_r2((&ft, &tl), (&fv, &vl), NearestValue::Bearing).unwrap();
        let depth = nearest_r2((&ft, &tl), (&fv, &vl), NearestValue::LnDepth).unwrap();
        assert!(
            bearing > 0.95 && depth < 0.5,
            "bearing {bearing}, depth {depth}"
        );
    }
}

#[cfg(test)]
mod load_tests {
    use super::*;
    use crate::config::TrackVlaConfig;
    use crate::model::loader::{load_for_training, save_checkpoint, LoadOptions, PRESET_TOKENIZER};

    fn model(seed: u64) -> TrackVla {
        let cfg = TrackVlaConfig::preset("tiny").expect("tiny preset");
        let tok = tokenizers::Tokenizer::from_bytes(PRESET_TOKENIZER).expect("tokenizer");
        let opts = LoadOptions {
            seed,
            ..Default::default()
        };
        load_for_training(cfg, tok, &opts).expect("model")
    }

    /// Every value of `vars`, in name order.
    fn all(vars: &[(String, Var)]) -> Vec<f32> {
        vars.iter()
            .flat_map(|(_, v)| {
                v.as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect()
    }

    /// A reused tower is the saved one, the rest of the model is untouched,
    /// and a tensor that is not in the file is an error when strict.
    #[test]
    fn load_tower_copies_the_tower_only() {
        let (a, b) = (model(1), model(2));
        let dir = tempfile::tempdir().unwrap();
        save_checkpoint(&a, PRESET_TOKENIZER, dir.path(), DType::F32).unwrap();
        let file = dir.path().join("model.safetensors");
        let rest = |m: &TrackVla| all(&crate::train::trainable_vars(m).unwrap());
        let tower = |m: &TrackVla| all(&tower_vars(m).unwrap());
        let llm_before = rest(&b);
        assert_ne!(tower(&a), tower(&b), "seeds 1 and 2 draw different towers");
        assert_ne!(llm_before, rest(&a));
        let n = load_tower(&file, &b).unwrap();
        assert_eq!(n, tower_vars(&b).unwrap().len());
        assert_eq!(tower(&a), tower(&b));
        assert_eq!(llm_before, rest(&b));
        let stray = vec![(
            "no.such.tensor".to_string(),
            tower_vars(&b).unwrap()[0].1.clone(),
        )];
        assert!(load_vars(&file, &stray, true).is_err());
        assert_eq!(load_vars(&file, &stray, false).unwrap(), 0);
    }
}
