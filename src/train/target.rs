//! Training-time auxiliary read-out of *which person the instruction names*:
//! a linear map from the condition (the LLM's last hidden state) to whether
//! the target is in the current frame, its bearing and its depth.
//!
//! The choice among people on DT and AT is limited by the LLM's condition,
//! not by the action head (docs/TRAINING.md): the condition does not carry
//! the target's position on unseen episodes. The
//! plan read-out ([`super::PlanProbe`]) asks for the plan, a function of
//! the target *and* the teacher's anticipation; this read-out asks for the
//! target alone, which the renderer's labels give exactly (the instruction's
//! gender and colours matched against the person of every fine cell).
//! Inference never uses it and it is not part of the checkpoint.

use candle_core::{DType, Tensor, Var};

use crate::error::Result;
use crate::sim::people::NamedColor;
use crate::train::pretrain::{FrameLabels, PersonLabel};

/// What the labels say about the instruction's target in a sample's current frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TargetLabel {
    /// The labels cannot tell (AT's "the first person you see", or two
    /// people in view that both fit the description): no loss.
    Unknown,
    /// No person in view fits the description.
    Unseen,
    /// One person fits: bearing in the crop ∈ [−1, 1] (cover-weighted mean
    /// cell column), ln depth − 1 (centred as in the tower's targets).
    Seen { bearing: f32, ln_depth: f32 },
}

/// The attributes an instruction names (the simulator's EVT-Bench-style templates, docs/SIM.md):
/// `None` for AT's instruction, which names none that tell people apart.
fn described(instruction: &str) -> Option<(Option<bool>, Option<u8>, Option<u8>)> {
    let words: Vec<String> = instruction
        .split(|c: char| !c.is_ascii_alphabetic())
        .filter(|w| !w.is_empty())
        .map(|w| w.to_ascii_lowercase())
        .collect();
    if words.iter().any(|w| w == "first") {
        return None;
    }
    let man = words.iter().find_map(|w| match w.as_str() {
        "man" => Some(true),
        "woman" => Some(false),
        _ => None,
    });
    let colour_before = |noun: &str| {
        let i = words.iter().position(|w| w == noun)?;
        let c = NamedColor::from_word(words.get(i.checked_sub(1)?)?)?;
        NamedColor::ALL
            .iter()
            .position(|x| *x == c)
            .map(|k| k as u8)
    };
    Some((man, colour_before("shirt"), colour_before("pants")))
}

/// The target label of a sample whose instruction is `instruction` and
/// whose current frame's labels are `l`.
pub fn target_label(instruction: &str, l: &FrameLabels) -> TargetLabel {
    let Some((man, shirt, pants)) = described(instruction) else {
        return TargetLabel::Unknown;
    };
    let fits = |p: &PersonLabel| {
        man.is_none_or(|m| p.man == m)
            && shirt.is_none_or(|s| p.shirt == s)
            && pants.is_none_or(|s| p.pants == s)
    };
    let people = l.people();
    let fitting: Vec<&PersonLabel> = people.iter().filter(|p| fits(p)).collect();
    let target = match fitting.as_slice() {
        [] => return TargetLabel::Unseen,
        [one] => **one,
        _ => return TargetLabel::Unknown,
    };
    let n = l.who.len();
    let g = (n as f64).sqrt().round().max(1.0) as usize;
    let (mut sum, mut weight) = (0f32, 0f32);
    for (j, p) in l.who.iter().enumerate() {
        if p.is_some_and(|p| p.same(&target)) {
            let w = l.cover.get(j).copied().unwrap_or(0.0).max(1e-3);
            sum += w * (2.0 * ((j % g) as f32 + 0.5) / g as f32 - 1.0);
            weight += w;
        }
    }
    TargetLabel::Seen {
        bearing: sum / weight.max(1e-6),
        ln_depth: target.depth.max(0.2).ln() - 1.0,
    }
}

/// Losses of one batch's read-out (scalars for logging).
pub struct TargetLoss {
    /// BCE(seen) + MSE(bearing) + MSE(ln depth), the last two over seen targets.
    pub total: Tensor,
    /// Share of the labelled samples whose seen / unseen the read-out gets right.
    pub seen_acc: f32,
    /// Mean absolute bearing error over the seen targets (crop units, [−1, 1]).
    pub bearing_mae: f32,
    /// Samples with a label.
    pub labelled: usize,
}

/// The read-out: `(B, D)` condition → (seen logit, bearing, ln depth − 1),
/// the same zero-initialised linear map as the plan read-out.
pub struct TargetProbe {
    map: super::PlanProbe,
    /// Weight of the ln depth's squared error against the bearing's.
    depth_weight: f64,
}

impl TargetProbe {
    /// A zero read-out from a condition of width `d`.
    pub fn new(d: usize, dev: &candle_core::Device) -> Result<Self> {
        Ok(Self {
            map: super::PlanProbe::new(d, 3, dev)?,
            depth_weight: 1.0,
        })
    }

    /// Weighs the ln depth's squared error by `w` (the bearing's by 1): the
    /// depth varies about a third as much as the bearing, so at 1 its share
    /// of the loss is small.
    pub fn with_depth_weight(mut self, w: f64) -> Self {
        self.depth_weight = w;
        self
    }

    pub fn vars(&self) -> Vec<Var> {
        self.map.vars()
    }

    /// `(B, D)` conditions → `(B, 3)`.
    pub fn forward(&self, cond: &Tensor) -> Result<Tensor> {
        self.map.forward(cond)
    }

    /// The read-out's loss over the samples with a label (`None` when no
    /// sample of the batch has one).
    pub fn loss(&self, cond: &Tensor, labels: &[TargetLabel]) -> Result<Option<TargetLoss>> {
        let dev = cond.device().clone();
        let rows: Vec<u32> = (0..labels.len() as u32)
            .filter(|&i| labels[i as usize] != TargetLabel::Unknown)
            .collect();
        if rows.is_empty() {
            return Ok(None);
        }
        let n = rows.len();
        let (mut seen, mut mask, mut value) = (Vec::new(), Vec::new(), Vec::new());
        for &i in &rows {
            match labels[i as usize] {
                TargetLabel::Seen { bearing, ln_depth } => {
                    seen.push(1f32);
                    mask.push(1f32);
                    value.extend([bearing, ln_depth]);
                }
                _ => {
                    seen.push(0.0);
                    mask.push(0.0);
                    value.extend([0.0, 0.0]);
                }
            }
        }
        let idx = Tensor::from_vec(rows, n, &dev)?;
        let out = self.forward(&cond.contiguous()?.index_select(&idx, 0)?)?;
        let logit = out.narrow(1, 0, 1)?.squeeze(1)?;
        let y = Tensor::from_vec(seen.clone(), n, &dev)?;
        let bce = (super::softplus(&logit)? - (&logit * &y)?)?.mean_all()?;
        let m = Tensor::from_vec(mask.clone(), (n, 1), &dev)?;
        let v = Tensor::from_vec(value, (n, 2), &dev)?;
        let diff = (out.narrow(1, 1, 2)? - v)?.broadcast_mul(&m)?;
        let n_seen = mask.iter().sum::<f32>();
        let w = Tensor::from_vec(vec![1f32, self.depth_weight as f32], (1, 2), &dev)?;
        let mse = (diff.sqr()?.broadcast_mul(&w)?.sum_all()? / (2.0 * n_seen.max(1.0) as f64))?;
        let logit_v = logit.to_vec1::<f32>()?;
        let right = logit_v
            .iter()
            .zip(&seen)
            .filter(|(l, s)| (**l > 0.0) == (**s > 0.5))
            .count();
        let bearing_err = diff.narrow(1, 0, 1)?.abs()?.sum_all()?.to_scalar::<f32>()?;
        Ok(Some(TargetLoss {
            total: (bce + mse)?,
            seen_acc: right as f32 / n as f32,
            bearing_mae: bearing_err / n_seen.max(1.0),
            labelled: n,
        }))
    }
}

/// How much of the instruction's target the condition carries on unseen
/// episodes: ridge read-outs (standardised features, penalty 0.1) fitted on
/// training samples' conditions and scored on held-out ones.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReadoutCheck {
    pub fit_samples: usize,
    pub held_out_samples: usize,
    /// R² of the seen target's bearing on the held-out samples.
    pub bearing_r2: f64,
    /// Mean absolute bearing error (crop units) there, and the constant's.
    pub bearing_mae: f64,
    pub const_bearing_mae: f64,
    /// The same error over held-out frames with two or more people in
    /// view (where the instruction decides), and how many there were.
    pub crowded_bearing_mae: f64,
    pub crowded_const_bearing_mae: f64,
    pub crowded_samples: usize,
    /// Of those, the ones whose target is not the nearest person (bearings
    /// more than [`NOT_NEAREST`] apart), and the read-out's mean distance
    /// from the target's bearing and from the nearest person's: a condition
    /// that follows whoever is nearest is close to the second.
    pub not_nearest_samples: usize,
    pub not_nearest_to_target_mae: f64,
    pub not_nearest_to_nearest_mae: f64,
    /// The same two distances for the frozen tower's own reading of the
    /// instruction's shirt colour ([`tower_reading`]; DT's samples): what
    /// the LLM could copy from its input.
    pub tower_samples: usize,
    pub tower_to_target_mae: f64,
    pub tower_to_nearest_mae: f64,
    /// R² of the seen target's ln depth on the held-out samples, its mean
    /// absolute error (ln m) there and the constant's: whether the
    /// condition carries how far the target is, which the plan's forward
    /// extent needs (docs/TRAINING.md).
    pub depth_r2: f64,
    pub depth_mae: f64,
    pub const_depth_mae: f64,
    /// The frozen tower's own reading of the seen target's ln depth (the
    /// named shirt colour's depth channel, [`tower_reading`], as is, no
    /// fit) on the held-out samples that name a shirt colour: R², mean
    /// absolute error and the constant's there. What the LLM could copy.
    pub tower_depth_samples: usize,
    pub tower_depth_r2: f64,
    pub tower_depth_mae: f64,
    pub tower_const_depth_mae: f64,
    /// Share of held-out samples (seen or unseen) whose seen / unseen a
    /// ridge read-out of ±1 gets right, and the majority class's share.
    pub seen_acc: f64,
    pub majority_seen_acc: f64,
}

/// The conditions (the LLM's last hidden state, a trailing 1 appended) of
/// `items`, through the inference path with zero noise.
fn conditions(
    model: &crate::model::TrackVla,
    bank: &super::FrameBank,
    items: &[&super::TrackItem],
    batch: usize,
) -> Result<Vec<Vec<f64>>> {
    let mut out = Vec::with_capacity(items.len());
    for chunk in items.chunks(batch.max(1)) {
        for o in super::track_items(model, bank, chunk)? {
            out.push(super::condition_features(&o)?);
        }
    }
    Ok(out)
}

/// Bearing gap (crop units) beyond which a crowded frame's target is "not
/// the nearest person" in [`ReadoutCheck`].
pub const NOT_NEAREST: f64 = 0.2;

/// A sample's target label and [`Crowd`], from its current frame's labels
/// (`Unknown` and `None` when the bank has no labels for it).
pub fn sample_label(item: &super::TrackItem, labels: &[FrameLabels]) -> (TargetLabel, Crowd) {
    let Some(l) = labels.get(item.current) else {
        return (TargetLabel::Unknown, None);
    };
    let n = crate::train::pretrain::NEAREST;
    let near = match l.global.get(n..n + 2) {
        Some([seen, b]) if *seen > 0.5 => Some(*b),
        _ => None,
    };
    (
        target_label(&item.instruction, l),
        near.filter(|_| l.people_in_view() >= 2),
    )
}

/// Whether a sample's target is seen but is not the nearest of the people
/// in view: where following whoever is nearest goes wrong.
pub fn not_nearest(label: TargetLabel, crowd: Crowd) -> bool {
    match (label, crowd) {
        (TargetLabel::Seen { bearing, .. }, Some(near)) => {
            (f64::from(near) - f64::from(bearing)).abs() > NOT_NEAREST
        }
        _ => false,
    }
}

/// Per sample of [`readout_check`]: where its frame shows two or more
/// people, the bearing of the nearest of them (`None` otherwise).
pub type Crowd = Option<f32>;

/// One side of [`readout_check`]: the frame bank, the samples, and per
/// sample its label and [`Crowd`].
pub type ReadoutSet<'a> = (
    &'a super::FrameBank,
    Vec<(&'a super::TrackItem, TargetLabel, Crowd)>,
);

/// Fits the read-outs on `fit` and scores them on `held_out` (samples
/// whose label is [`TargetLabel::Unknown`] are skipped).
pub fn readout_check(
    model: &crate::model::TrackVla,
    fit: ReadoutSet,
    held_out: ReadoutSet,
) -> Result<ReadoutCheck> {
    let known = |s: &ReadoutSet| -> Vec<(usize, TargetLabel, Crowd)> {
        s.1.iter()
            .enumerate()
            .filter(|(_, (_, l, _))| *l != TargetLabel::Unknown)
            .map(|(i, (_, l, c))| (i, *l, *c))
            .collect()
    };
    let (kf, kh) = (known(&fit), known(&held_out));
    let items_f: Vec<&super::TrackItem> = kf.iter().map(|(i, _, _)| fit.1[*i].0).collect();
    let items_h: Vec<&super::TrackItem> = kh.iter().map(|(i, _, _)| held_out.1[*i].0).collect();
    let xf = conditions(model, fit.0, &items_f, 16)?;
    let xh = conditions(model, held_out.0, &items_h, 16)?;
    let lf: Vec<(TargetLabel, Crowd)> = kf.iter().map(|(_, l, c)| (*l, *c)).collect();
    let lh: Vec<(TargetLabel, Crowd)> = kh.iter().map(|(_, l, c)| (*l, *c)).collect();
    let mut r = score_readout(xf, &lf, xh, &lh)?;
    // The tower's own answer where the instruction names a shirt colour:
    // its bearing where the target is not the nearest, its depth wherever
    // the target is seen.
    let (mut to_t, mut to_n, mut n) = (0f64, 0f64, 0usize);
    let mut pairs = Vec::new();
    for (it, (l, c)) in items_h.iter().zip(&lh) {
        let TargetLabel::Seen { bearing, ln_depth } = l else {
            continue;
        };
        let Some((b, d)) = tower_reading(held_out.0, it)? else {
            continue;
        };
        pairs.push((f64::from(d), f64::from(*ln_depth)));
        if let (true, Some(near)) = (not_nearest(*l, *c), c) {
            to_t += (b - bearing).abs() as f64;
            to_n += (b - near).abs() as f64;
            n += 1;
        }
    }
    r.tower_samples = n;
    r.tower_to_target_mae = to_t / n.max(1) as f64;
    r.tower_to_nearest_mae = to_n / n.max(1) as f64;
    (
        r.tower_depth_samples,
        r.tower_depth_r2,
        r.tower_depth_mae,
        r.tower_const_depth_mae,
    ) = reading_scores(&pairs);
    Ok(r)
}

/// (n, R², mean absolute error, the constant's error) of readings against
/// truths `(reading, truth)`, taken as they are: the constant is the truths'
/// mean.
fn reading_scores(pairs: &[(f64, f64)]) -> (usize, f64, f64, f64) {
    let n = pairs.len();
    if n == 0 {
        return (0, 0.0, 0.0, 0.0);
    }
    let nf = n as f64;
    let mean = pairs.iter().map(|p| p.1).sum::<f64>() / nf;
    let sse = pairs.iter().map(|(x, y)| (x - y).powi(2)).sum::<f64>();
    let sst = pairs.iter().map(|(_, y)| (y - mean).powi(2)).sum::<f64>();
    let mae = pairs.iter().map(|(x, y)| (x - y).abs()).sum::<f64>() / nf;
    let cmae = pairs.iter().map(|(_, y)| (y - mean).abs()).sum::<f64>() / nf;
    let r2 = if sst > 0.0 { 1.0 - sse / sst } else { 0.0 };
    (n, r2, mae, cmae)
}

/// The bearing and ln depth − 1 the frozen tower reports, in the mean of
/// the current frame's fine tokens, for the shirt colour the instruction
/// names (its frame-summary channels, [`crate::train::pretrain::cell_targets`]);
/// `None` when the instruction names none or the tokens are narrower.
pub fn tower_reading(
    bank: &super::FrameBank,
    item: &super::TrackItem,
) -> Result<Option<(f32, f32)>> {
    let Some((_, Some(shirt), _)) = described(&item.instruction) else {
        return Ok(None);
    };
    let ch = crate::train::pretrain::T_GLOBAL + 3 * shirt as usize + 1;
    let fine = bank.tokens(item.current)?.fine;
    if fine.dim(1)? <= ch + 1 {
        return Ok(None);
    }
    let mean = fine.to_dtype(DType::F32)?.mean(0)?;
    Ok(Some((
        mean.get(ch)?.to_scalar::<f32>()?,
        mean.get(ch + 1)?.to_scalar::<f32>()?,
    )))
}

/// [`readout_check`]'s scores for given features (a trailing 1 in each
/// row) and their (label, crowded) pairs, none of them `Unknown`.
pub fn score_readout(
    mut xf: Vec<Vec<f64>>,
    kf: &[(TargetLabel, Crowd)],
    mut xh: Vec<Vec<f64>>,
    kh: &[(TargetLabel, Crowd)],
) -> Result<ReadoutCheck> {
    super::standardise(&mut xf, &mut xh);
    let seen_y = |k: &[(TargetLabel, Crowd)]| -> Vec<f64> {
        k.iter()
            .map(|(l, _)| match l {
                TargetLabel::Seen { .. } => 1.0,
                _ => -1.0,
            })
            .collect()
    };
    let (sf, sh) = (seen_y(kf), seen_y(kh));
    let dot = |x: &[f64], w: &[f64]| x.iter().zip(w).map(|(a, b)| a * b).sum::<f64>();
    let w_seen = crate::train::pretrain::ridge_fit(&xf, &sf, 0.1)?;
    let right = xh
        .iter()
        .zip(&sh)
        .filter(|(x, y)| (dot(x, &w_seen) > 0.0) == (**y > 0.0))
        .count();
    let pos = sh.iter().filter(|y| **y > 0.0).count();
    let n_h = sh.len().max(1) as f64;
    // Bearing: seen targets only.
    let bearing = |k: &[(TargetLabel, Crowd)], x: &[Vec<f64>]| {
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        let mut crowd = Vec::new();
        for ((l, c), xi) in k.iter().zip(x) {
            if let TargetLabel::Seen { bearing, .. } = l {
                xs.push(xi.clone());
                ys.push(f64::from(*bearing));
                crowd.push(*c);
            }
        }
        (xs, ys, crowd)
    };
    let (bxf, byf, _) = bearing(kf, &xf);
    let (bxh, byh, bch) = bearing(kh, &xh);
    let r2 = crate::train::pretrain::ridge_r2((&bxf, &byf), (&bxh, &byh), 0.1)?;
    let w = crate::train::pretrain::ridge_fit(&bxf, &byf, 0.1)?;
    let mean = byf.iter().sum::<f64>() / byf.len().max(1) as f64;
    let (mut mae, mut cmae, mut cr, mut ccr, mut nc) = (0f64, 0f64, 0f64, 0f64, 0usize);
    let (mut other_t, mut other_n, mut other) = (0f64, 0f64, 0usize);
    for ((x, y), c) in bxh.iter().zip(&byh).zip(&bch) {
        let p = dot(x, &w);
        let (e, ce) = ((p - y).abs(), (mean - y).abs());
        mae += e;
        cmae += ce;
        if let Some(near) = c {
            cr += e;
            ccr += ce;
            nc += 1;
            let near = f64::from(*near);
            if (near - y).abs() > NOT_NEAREST {
                other_t += e;
                other_n += (p - near).abs();
                other += 1;
            }
        }
    }
    // Depth: seen targets only, as the bearing.
    let depth = |k: &[(TargetLabel, Crowd)], x: &[Vec<f64>]| {
        k.iter()
            .zip(x)
            .filter_map(|((l, _), xi)| match l {
                TargetLabel::Seen { ln_depth, .. } => Some((xi.clone(), f64::from(*ln_depth))),
                _ => None,
            })
            .unzip::<_, _, Vec<_>, Vec<_>>()
    };
    let (dxf, dyf) = depth(kf, &xf);
    let (dxh, dyh) = depth(kh, &xh);
    let depth_r2 = crate::train::pretrain::ridge_r2((&dxf, &dyf), (&dxh, &dyh), 0.1)?;
    let wd = crate::train::pretrain::ridge_fit(&dxf, &dyf, 0.1)?;
    let dmean = dyf.iter().sum::<f64>() / dyf.len().max(1) as f64;
    let nd = dyh.len().max(1) as f64;
    let depth_mae = dxh
        .iter()
        .zip(&dyh)
        .map(|(x, y)| (dot(x, &wd) - y).abs())
        .sum::<f64>()
        / nd;
    let const_depth_mae = dyh.iter().map(|y| (dmean - y).abs()).sum::<f64>() / nd;
    let nb = byh.len().max(1) as f64;
    Ok(ReadoutCheck {
        depth_r2,
        depth_mae,
        const_depth_mae,
        fit_samples: kf.len(),
        held_out_samples: kh.len(),
        bearing_r2: r2,
        bearing_mae: mae / nb,
        const_bearing_mae: cmae / nb,
        crowded_bearing_mae: cr / nc.max(1) as f64,
        crowded_const_bearing_mae: ccr / nc.max(1) as f64,
        crowded_samples: nc,
        not_nearest_samples: other,
        not_nearest_to_target_mae: other_t / other.max(1) as f64,
        not_nearest_to_nearest_mae: other_n / other.max(1) as f64,
        seen_acc: right as f64 / n_h,
        majority_seen_acc: pos.max(sh.len() - pos) as f64 / n_h,
        ..Default::default()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::Optimizer;

    /// A 2 × 2 grid: `cells` gives, per cell, the person covering it.
    fn frame(cells: [Option<PersonLabel>; 4]) -> FrameLabels {
        FrameLabels {
            cover: cells.iter().map(|c| f32::from(c.is_some())).collect(),
            who: cells.to_vec(),
            global: Vec::new(),
        }
    }

    fn person(man: bool, shirt: NamedColor, pants: NamedColor, depth: f32) -> PersonLabel {
        let k = |c: NamedColor| NamedColor::ALL.iter().position(|x| *x == c).unwrap_or(0) as u8;
        PersonLabel {
            shirt: k(shirt),
            pants: k(pants),
            man,
            depth,
        }
    }

    #[test]
    fn the_described_person_is_found_among_distractors() {
        let target = person(true, NamedColor::Red, NamedColor::Blue, 2.0);
        // Same shirt and gender, other pants: a distractor DT allows.
        let other = person(true, NamedColor::Red, NamedColor::Black, 3.0);
        let l = frame([Some(other), None, None, Some(target)]);
        let got = target_label("Follow the man in the red shirt and blue pants", &l);
        assert_eq!(
            got,
            TargetLabel::Seen {
                bearing: 0.5,
                ln_depth: 2f32.ln() - 1.0
            }
        );
        let swapped = target_label("Track the man in the red shirt and the black pants", &l);
        assert!(matches!(swapped, TargetLabel::Seen { bearing, .. } if bearing == -0.5));
        let absent = target_label("Follow the woman wearing a red shirt and blue pants", &l);
        assert_eq!(absent, TargetLabel::Unseen);
    }

    #[test]
    fn ambiguous_frames_and_at_get_no_label() {
        let a = person(false, NamedColor::Green, NamedColor::Gray, 2.0);
        let b = person(false, NamedColor::Green, NamedColor::Gray, 4.0);
        let two = frame([Some(a), Some(a), Some(b), None]);
        assert_eq!(
            target_label("Follow the first person you see", &two),
            TargetLabel::Unknown
        );
        assert_eq!(target_label("Follow the woman", &two), TargetLabel::Unknown);
        let one = frame([Some(a), Some(a), None, None]);
        assert!(matches!(
            target_label("Follow the person", &one),
            TargetLabel::Seen { bearing, .. } if bearing.abs() < 1e-6
        ));
        assert_eq!(
            target_label("Follow the first person you see", &one),
            TargetLabel::Unknown
        );
        assert_eq!(
            target_label("Follow the person", &frame([None; 4])),
            TargetLabel::Unseen
        );
    }

    /// The read-out fits a linearly coded target and, while it does not fit,
    /// passes a gradient back into the condition.
    #[test]
    fn probe_learns_and_feeds_the_condition() -> Result<()> {
        let dev = candle_core::Device::Cpu;
        let (b, d) = (24usize, 5usize);
        let c: Vec<f32> = (0..b * d)
            .map(|i| ((i * 7919) % 97) as f32 / 48.0 - 1.0)
            .collect();
        let cv = c.clone();
        let cond = Var::from_vec(c, (b, d), &dev)?;
        let labels: Vec<TargetLabel> = (0..b)
            .map(|i| match i % 3 {
                0 => TargetLabel::Unknown,
                1 if cv[i * d] < 0.0 => TargetLabel::Unseen,
                _ => TargetLabel::Seen {
                    bearing: 0.5 * cv[i * d + 1] - 0.3 * cv[i * d + 2],
                    ln_depth: 0.2 * cv[i * d + 3],
                },
            })
            .collect();
        let probe = TargetProbe::new(d, &dev)?;
        let mut opt = super::super::adamw(
            probe.vars(),
            &super::super::TrainOptions {
                lr: 0.05,
                ..Default::default()
            },
        )?;
        let first = probe
            .loss(cond.as_tensor(), &labels)?
            .ok_or_else(|| crate::error::Error::Invalid("no labels".into()))?;
        assert_eq!(first.labelled, 16);
        let first_v = first.total.to_scalar::<f32>()?;
        let g = first.total.backward()?;
        let gc = g
            .get(cond.as_tensor())
            .ok_or_else(|| crate::error::Error::Invalid("no condition gradient".into()))?;
        assert_eq!(gc.abs()?.sum_all()?.to_scalar::<f32>()?, 0.0, "zero probe");
        for _ in 0..600 {
            let l = probe
                .loss(cond.as_tensor(), &labels)?
                .ok_or_else(|| crate::error::Error::Invalid("no labels".into()))?;
            opt.backward_step(&l.total)?;
        }
        let last = probe
            .loss(cond.as_tensor(), &labels)?
            .ok_or_else(|| crate::error::Error::Invalid("no labels".into()))?;
        assert!(last.bearing_mae < 0.05, "bearing MAE {}", last.bearing_mae);
        assert!(last.total.to_scalar::<f32>()? < 0.5 * first_v);
        let g = last.total.backward()?;
        let gc = g
            .get(cond.as_tensor())
            .ok_or_else(|| crate::error::Error::Invalid("no condition gradient".into()))?;
        assert!(gc.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        assert!(probe
            .loss(cond.as_tensor(), &[TargetLabel::Unknown; 24])?
            .is_none());
        Ok(())
    }
    /// At a zero read-out the loss is ln 2 + (Σ bearing² + w Σ depth²) / 2n
    /// over the n seen targets: the depth weight scales the depth term alone.
    #[test]
    fn depth_weight_scales_the_depth_term() -> Result<()> {
        let dev = candle_core::Device::Cpu;
        let cond = Tensor::ones((3, 4), candle_core::DType::F32, &dev)?;
        let labels = [
            TargetLabel::Seen {
                bearing: 0.5,
                ln_depth: 0.2,
            },
            TargetLabel::Seen {
                bearing: -0.25,
                ln_depth: -0.4,
            },
            TargetLabel::Unseen,
        ];
        let total = |w: f64| -> Result<f64> {
            let probe = TargetProbe::new(4, &dev)?.with_depth_weight(w);
            let l = probe
                .loss(&cond, &labels)?
                .ok_or_else(|| crate::error::Error::Invalid("no labels".into()))?;
            Ok(f64::from(l.total.to_scalar::<f32>()?))
        };
        let (b2, d2) = (0.25 + 0.0625, 0.04 + 0.16);
        for w in [1.0, 8.0] {
            let want = 2f64.ln() + (b2 + w * d2) / 4.0;
            let got = total(w)?;
            assert!((got - want).abs() < 1e-5, "w {w}: {got} vs {want}");
        }
        Ok(())
    }

    /// The scores see a linearly coded bearing and seen flag, and not noise.
    #[test]
    fn readout_scores_tell_signal_from_noise() -> Result<()> {
        let make = |n: usize, off: usize, signal: bool| {
            let mut x = Vec::new();
            let mut k = Vec::new();
            for i in 0..n {
                let j = i + off;
                let b = ((j * 37) % 41) as f32 / 20.0 - 1.0;
                let seen = !j.is_multiple_of(4);
                let noise = |m: usize| ((j * 7919 + m * 104729) % 1009) as f64 / 504.5 - 1.0;
                let d = ((j * 53) % 29) as f32 / 14.0 - 1.0;
                let code = if signal { f64::from(b) } else { noise(9) };
                let dcode = if signal { f64::from(d) } else { noise(13) };
                let flag = if signal {
                    f64::from(u8::from(seen))
                } else {
                    noise(11)
                };
                x.push(vec![code, flag, dcode, noise(1), noise(2), noise(3), 1.0]);
                let l = match seen {
                    true => TargetLabel::Seen {
                        bearing: b,
                        ln_depth: d,
                    },
                    false => TargetLabel::Unseen,
                };
                k.push((l, j.is_multiple_of(3).then_some(-b)));
            }
            (x, k)
        };
        let (xf, kf) = make(300, 0, true);
        let (xh, kh) = make(100, 1000, true);
        let r = score_readout(xf, &kf, xh, &kh)?;
        assert!(r.bearing_r2 > 0.95 && r.seen_acc > 0.95, "{r:?}");
        assert!(r.bearing_mae < 0.2 * r.const_bearing_mae, "{r:?}");
        assert!(
            r.crowded_samples > 10 && r.crowded_bearing_mae < 0.1,
            "{r:?}"
        );
        assert!(r.not_nearest_samples > 5, "{r:?}");
        assert!(r.not_nearest_to_target_mae < 0.5 * r.not_nearest_to_nearest_mae);
        assert!(r.depth_r2 > 0.95, "{r:?}");
        assert!(r.depth_mae < 0.2 * r.const_depth_mae, "{r:?}");
        let (xf, kf) = make(300, 0, false);
        let (xh, kh) = make(100, 1000, false);
        let r = score_readout(xf, &kf, xh, &kh)?;
        assert!(r.bearing_r2 < 0.2 && r.seen_acc < 0.9, "{r:?}");
        assert!(
            r.depth_r2 < 0.2 && r.depth_mae > 0.8 * r.const_depth_mae,
            "{r:?}"
        );
        Ok(())
    }
    /// The tower's reading is the named shirt colour's bearing and depth channels,
    /// averaged over the fine tokens; none without a shirt colour.
    #[test]
    fn tower_reading_reads_the_named_colour_slots() -> Result<()> {
        let dev = candle_core::Device::Cpu;
        let c = crate::train::pretrain::TARGET_DIMS;
        let blue = NamedColor::ALL
            .iter()
            .position(|x| *x == NamedColor::Blue)
            .unwrap_or(0);
        let ch = crate::train::pretrain::T_GLOBAL + 3 * blue + 1;
        let mut v = vec![0f32; 4 * c];
        for (cell, b) in [0.2f32, 0.4, 0.6, 0.8].iter().enumerate() {
            v[cell * c + ch] = *b;
            v[cell * c + ch + 1] = -*b; // its depth channel
            v[cell * c + ch - 3] = 9.0; // the slot before: another colour's
        }
        let mut bank = super::super::FrameBank::default();
        bank.fine.push(Tensor::from_vec(v, (4, c), &dev)?);
        bank.coarse.push(Tensor::zeros((1, c), DType::F32, &dev)?);
        let item = |instruction: &str| super::super::TrackItem {
            history: Vec::new(),
            current: 0,
            instruction: instruction.to_string(),
            waypoints: Vec::new(),
        };
        let r = tower_reading(
            &bank,
            &item("Follow the man in the blue shirt and red pants"),
        )?;
        assert!(
            r.is_some_and(|(b, d)| (b - 0.5).abs() < 1e-6 && (d + 0.5).abs() < 1e-6),
            "{r:?}"
        );
        assert_eq!(tower_reading(&bank, &item("Follow the man"))?, None);
        Ok(())
    }

    /// Readings taken as they are: exact ones score R² 1 and error 0, the
    /// truths' mean scores R² 0 and the constant's error, an offset costs.
    #[test]
    fn reading_scores_against_the_constant() {
        let truth = [0.1, 0.3, -0.2, 0.4];
        let exact: Vec<(f64, f64)> = truth.iter().map(|&y| (y, y)).collect();
        let (n, r2, mae, cmae) = reading_scores(&exact);
        assert_eq!(n, 4);
        assert!((r2 - 1.0).abs() < 1e-12 && mae < 1e-12, "{r2} {mae}");
        assert!((cmae - 0.2).abs() < 1e-12, "{cmae}");
        let mean: Vec<(f64, f64)> = truth.iter().map(|&y| (0.15, y)).collect();
        let (_, r2, mae, _) = reading_scores(&mean);
        assert!(r2.abs() < 1e-12 && (mae - cmae).abs() < 1e-12);
        let off: Vec<(f64, f64)> = truth.iter().map(|&y| (y + 0.5, y)).collect();
        assert!(reading_scores(&off).1 < -1.0);
        assert_eq!(reading_scores(&[]).0, 0);
    }
}
