//! Training of the tiny TrackVLA: tracking samples (expert
//! waypoints) and recognition VQA samples, the loss of SPEC §1, AdamW with
//! linear warm-up and cosine decay, anchors by K-means++.
//!
//! The vision tower is frozen (as the paper freezes EVA-CLIP), so every
//! frame's pooled tokens are computed once and cached in a [`FrameBank`];
//! the projector, the LLM and the action head are trained.

pub mod aggregate;
pub mod cli;
pub mod data;
pub mod diag;
pub mod drives;
pub mod fit;
pub mod gather;
pub mod kmeans;
pub mod plan;
pub mod plot;
pub mod pretrain;
pub mod report;
pub mod run;
pub mod target;
pub mod tower;
pub mod vocab;

use candle_core::{DType, Tensor, Var, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::{Rng, SeedableRng};
use rand_distr::Distribution;

use crate::error::{Error, Result};
use crate::model::tokenizer::encode_plain;
use crate::model::TrackVla;

/// Cached, detached vision tokens of every training frame.
#[derive(Default)]
pub struct FrameBank {
    /// Per frame `(coarse², C)`.
    pub coarse: Vec<Tensor>,
    /// Per frame `(fine², C)`.
    pub fine: Vec<Tensor>,
}

impl FrameBank {
    /// Encodes `images` with the model's frozen tower and appends them; returns their ids.
    pub fn add(&mut self, model: &TrackVla, images: &[image::RgbImage]) -> Result<Vec<usize>> {
        self.push_encoded(&model.encode_images(images)?)
    }

    /// Appends already encoded frames (detached); returns their ids.
    pub fn push_encoded(&mut self, enc: &crate::model::EncodedFrames) -> Result<Vec<usize>> {
        let first = self.coarse.len();
        for f in enc.frames()? {
            self.coarse.push(f.coarse.detach());
            self.fine.push(f.fine.detach());
        }
        Ok((first..self.coarse.len()).collect())
    }

    /// Frame `i`'s tokens as the model's inference calls take them.
    pub fn tokens(&self, i: usize) -> Result<crate::model::FrameTokens> {
        match (self.coarse.get(i), self.fine.get(i)) {
            (Some(c), Some(f)) => Ok(crate::model::FrameTokens {
                coarse: c.clone(),
                fine: f.clone(),
            }),
            _ => Err(Error::Invalid(format!(
                "frame {i} is not in the bank ({} frames)",
                self.len()
            ))),
        }
    }

    pub fn len(&self) -> usize {
        self.coarse.len()
    }
    pub fn is_empty(&self) -> bool {
        self.coarse.is_empty()
    }
}

/// One tracking sample: frames (ids in the bank, oldest first), instruction,
/// and the expert's waypoints at the current frame.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrackItem {
    pub history: Vec<usize>,
    pub current: usize,
    pub instruction: String,
    pub waypoints: Vec<[f32; 3]>,
}

/// The tracking samples with every one whose current frame shows two or
/// more people (`labels` by frame id) repeated `repeat` times, so that a
/// uniform draw over the result sees them `repeat` times as often; returns
/// the samples and how many show two or more people. `repeat` ≤ 1 keeps the
/// draw uniform (SPEC's recipe).
pub fn repeat_choice_samples(
    track: &[TrackItem],
    labels: &[pretrain::FrameLabels],
    repeat: usize,
) -> (Vec<TrackItem>, usize) {
    let mut out = Vec::with_capacity(track.len());
    let mut crowded = 0;
    for t in track {
        let crowd = labels
            .get(t.current)
            .is_some_and(|l| l.people_in_view() >= 2);
        crowded += usize::from(crowd);
        let n = if crowd { repeat.max(1) } else { 1 };
        out.extend(std::iter::repeat_n(t, n).cloned());
    }
    (out, crowded)
}

/// The forward extent of a sample's plan: its last waypoint's x (metres
/// ahead of the robot; negative when the teacher backs off).
pub fn plan_extent(item: &TrackItem) -> Option<f32> {
    item.waypoints.last().map(|w| w[0])
}

/// The bounds of the plan extent's tails over `track`: a sample is in a
/// tail when its extent is at most the `tail`-quantile or at least the
/// (1 − `tail`)-quantile. These are the plans (backing off from a near
/// target, striding after a far one) that a condition without the target's
/// distance compresses towards the mean (docs/TRAINING.md).
/// `None` for an empty `track` or a `tail` outside (0, 0.5).
pub fn plan_extent_tails(track: &[TrackItem], tail: f64) -> Option<(f32, f32)> {
    if !(tail > 0.0 && tail < 0.5) {
        return None;
    }
    let mut x: Vec<f32> = track.iter().filter_map(plan_extent).collect();
    if x.is_empty() {
        return None;
    }
    x.sort_by(f32::total_cmp);
    let last = (x.len() - 1) as f64;
    let lo = x[(tail * last).floor() as usize];
    let hi = x[((1.0 - tail) * last).ceil() as usize];
    Some((lo, hi))
}

/// Whether `item`'s plan extent lies in the tails `(lo, hi)` of
/// [`plan_extent_tails`].
pub fn in_extent_tails(item: &TrackItem, (lo, hi): (f32, f32)) -> bool {
    plan_extent(item).is_some_and(|x| x <= lo || x >= hi)
}

/// One recognition sample: frames, a question and its answer.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct VqaItem {
    pub frames: Vec<usize>,
    pub question: String,
    pub answer: String,
}

/// Hyper-parameters of a run (defaults: SPEC §1 loss weights).
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainOptions {
    pub steps: usize,
    /// Tracking samples per step.
    pub batch_track: usize,
    /// VQA samples per step (the recipe: as many as `batch_track`).
    pub batch_vqa: usize,
    pub lr: f64,
    pub min_lr_ratio: f64,
    pub warmup_steps: usize,
    pub weight_decay: f64,
    /// λ: weight of the anchor classification loss.
    pub lambda: f64,
    /// α: weight of the text loss.
    pub alpha: f64,
    /// Training timesteps are drawn from U{0..t_max-1}.
    pub t_max: usize,
    pub seed: u64,
    /// β: weight of the auxiliary plan read-out ([`PlanProbe`]); 0 trains
    /// with SPEC §1's loss alone.
    pub plan_probe: f64,
    /// γ: weight of the auxiliary target read-out ([`target::TargetProbe`]:
    /// whether the instruction's person is in view, its bearing and depth);
    /// 0: none.
    pub target_probe: f64,
    /// Weight of the target's ln depth within the target read-out's loss
    /// (1: bearing and depth alike).
    pub target_depth_weight: f64,
    /// Stop after this many steps while the schedule still spans `steps`
    /// (replays a run that a time budget stopped early); `None` runs them all.
    pub stop_after: Option<usize>,
    /// Soft anchor labels: the classifier's target for anchor k is
    /// ∝ exp(−(d_k − d_min)/τ), d_k the anchor's mean waypoint distance (m) from
    /// the plan, instead of one-hot on the nearest; credit for anchors that go
    /// nearly as far. τ in metres; 0 or less: one-hot (SPEC §1).
    pub soft_anchor_temp: f64,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            steps: 1000,
            batch_track: 8,
            batch_vqa: 8,
            lr: 1e-3,
            min_lr_ratio: 0.05,
            warmup_steps: 50,
            weight_decay: 0.01,
            lambda: 100.0,
            alpha: 1.0,
            t_max: 50,
            seed: 0,
            plan_probe: 0.0,
            target_probe: 0.0,
            target_depth_weight: 1.0,
            stop_after: None,
            soft_anchor_temp: 0.0,
        }
    }
}

/// Training-time auxiliary read-out: a linear map from the condition (the
/// LLM's last hidden state) to the normalised teacher plan, trained by MSE.
/// It gives the LLM a direct gradient to carry the plan in its last
/// position, where the anchor classifier can read it (docs/TRAINING.md
/// compares runs with and without it). Not part of the checkpoint
/// (inference never uses it).
pub struct PlanProbe {
    w: Var,
    b: Var,
}

impl PlanProbe {
    /// A zero read-out from width `d` to `out` plan values.
    pub fn new(d: usize, out: usize, dev: &candle_core::Device) -> Result<Self> {
        Ok(Self {
            w: Var::zeros((d, out), DType::F32, dev)?,
            b: Var::zeros(out, DType::F32, dev)?,
        })
    }

    pub fn vars(&self) -> Vec<Var> {
        vec![self.w.clone(), self.b.clone()]
    }

    /// `(B, D)` conditions → `(B, out)` normalised plans.
    pub fn forward(&self, cond: &Tensor) -> Result<Tensor> {
        Ok(cond
            .to_dtype(DType::F32)?
            .matmul(self.w.as_tensor())?
            .broadcast_add(self.b.as_tensor())?)
    }
}

/// Learning rate at `step`: linear warm-up, then cosine decay to `min_lr_ratio·lr`.
pub fn lr_at(o: &TrainOptions, step: usize) -> f64 {
    if step < o.warmup_steps {
        return o.lr * (step + 1) as f64 / o.warmup_steps as f64;
    }
    let span = o.steps.saturating_sub(o.warmup_steps).max(1);
    let p = ((step - o.warmup_steps) as f64 / span as f64).min(1.0);
    let min = o.lr * o.min_lr_ratio;
    min + (o.lr - min) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
}

/// Losses of one batch (scalars for logging; `total` keeps the graph).
pub struct BatchLoss {
    pub total: Tensor,
    pub track: f32,
    pub mse: f32,
    pub bce: f32,
    pub text: f32,
    /// MSE of the plan read-out (0 without one).
    pub probe: f32,
    /// Loss of the target read-out (0 without one or without labels).
    pub target: f32,
    /// Its mean absolute bearing error over the batch's seen targets.
    pub target_bearing_mae: f32,
}

/// Planar (x, y) distance of two waypoints, metres.
fn xy_dist(p: &[f32], q: &[f32; 3]) -> f32 {
    ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()
}

/// Each anchor's mean L2 distance of the (x, y) waypoints from a trajectory, metres.
fn anchor_distances(anchors: &[Vec<[f32; 3]>], traj: &[[f32; 3]]) -> Vec<f32> {
    anchors
        .iter()
        .map(|a| {
            a.iter().zip(traj).map(|(p, q)| xy_dist(p, q)).sum::<f32>() / traj.len().max(1) as f32
        })
        .collect()
}

/// Index of the anchor nearest to a trajectory: mean L2 distance of the (x, y) waypoints.
pub fn nearest_anchor(anchors: &[Vec<[f32; 3]>], traj: &[[f32; 3]]) -> usize {
    let mut best = (0, f32::INFINITY);
    for (i, d) in anchor_distances(anchors, traj).into_iter().enumerate() {
        if d < best.1 {
            best = (i, d);
        }
    }
    best.0
}

/// Soft classifier targets over the anchors (summing to 1): anchor k gets
/// ∝ exp(−(d_k − d_min)/τ), d_k its distance from `traj` as [`nearest_anchor`]
/// measures it, so the nearest gets the largest share.
pub fn soft_anchor_labels(anchors: &[Vec<[f32; 3]>], traj: &[[f32; 3]], temp: f64) -> Vec<f32> {
    let d = anchor_distances(anchors, traj);
    let dmin = d.iter().copied().fold(f32::INFINITY, f32::min);
    let w: Vec<f64> = d
        .iter()
        .map(|&x| (-f64::from(x - dmin) / temp).exp())
        .collect();
    let z: f64 = w.iter().sum();
    w.iter().map(|x| (x / z) as f32).collect()
}

/// log(1 + e^x) computed stably with differentiable ops.
pub(crate) fn softplus(x: &Tensor) -> Result<Tensor> {
    let relu = x.relu()?;
    let log1p = ((x.abs()?.neg()?.exp()? + 1.0)?).log()?;
    Ok((relu + log1p)?)
}

/// Teacher plans in the head's normalised space, clipped to [−1, 1] like the
/// head's output: `(B, Nw·3)` in `dt`.
fn normalised_plans(
    head: &crate::model::action_head::ActionHead,
    waypoints: &[&[[f32; 3]]],
    dev: &candle_core::Device,
    dt: DType,
) -> Result<Tensor> {
    let nw = head.config().num_waypoints;
    let flat: Vec<f32> = waypoints
        .iter()
        .flat_map(|w| w.iter().flatten())
        .copied()
        .collect();
    let gt = Tensor::from_vec(flat, (waypoints.len(), nw, 3), dev)?.to_dtype(dt)?;
    Ok(head
        .normalise(&gt)?
        .reshape((waypoints.len(), nw * 3))?
        .clamp(-1f32, 1f32)?)
}

/// The action head's part of SPEC §1's loss for conditions `cond` `(B, D)` and
/// the expert's plans: (MSE of the positive anchor's x̂₀ averaged over the
/// Nw·3 values, BCE summed over the M anchors), each a mean over the batch.
pub fn head_loss(
    head: &crate::model::action_head::ActionHead,
    cond: &Tensor,
    waypoints: &[&[[f32; 3]]],
    opts: &TrainOptions,
    rng: &mut impl Rng,
) -> Result<(Tensor, Tensor)> {
    let dev = cond.device().clone();
    let bt = waypoints.len();
    let cfg = head.config();
    let (m, nw) = (cfg.num_anchors, cfg.num_waypoints);
    let anchors_t = head.anchors().detach();
    let anchors: Vec<Vec<[f32; 3]>> = anchors_t
        .to_dtype(DType::F32)?
        .to_vec3::<f32>()?
        .into_iter()
        .map(|a| a.into_iter().map(|w| [w[0], w[1], w[2]]).collect())
        .collect();
    let a = head.normalise(&anchors_t)?.reshape((1, m, nw * 3))?;
    let mut pos = Vec::with_capacity(bt);
    let mut onehot = vec![0f32; bt * m];
    let mut ts = Vec::with_capacity(bt);
    let mut c0 = Vec::with_capacity(bt);
    let mut c1 = Vec::with_capacity(bt);
    for (b, w) in waypoints.iter().enumerate() {
        if w.len() != nw {
            return Err(Error::Invalid(format!(
                "sample has {} waypoints, the head predicts {nw}",
                w.len()
            )));
        }
        let p = nearest_anchor(&anchors, w);
        pos.push(p as u32);
        if opts.soft_anchor_temp > 0.0 {
            let row = soft_anchor_labels(&anchors, w, opts.soft_anchor_temp);
            onehot[b * m..(b + 1) * m].copy_from_slice(&row);
        } else {
            onehot[b * m + p] = 1.0;
        }
        let t = rng.random_range(0..opts.t_max.max(1));
        let ab = head.schedule().alpha_bar(Some(t));
        ts.push(t);
        c0.push(ab.sqrt() as f32);
        c1.push((1.0 - ab).sqrt() as f32);
    }
    let dt = a.dtype();
    let gt = normalised_plans(head, waypoints, &dev, dt)?;
    let eps: Vec<f32> = (0..bt * m * nw * 3)
        .map(|_| rand_distr::StandardNormal.sample(rng))
        .collect();
    let eps = Tensor::from_vec(eps, (bt, m, nw * 3), &dev)?.to_dtype(dt)?;
    let c0 = Tensor::from_vec(c0, (bt, 1, 1), &dev)?.to_dtype(dt)?;
    let c1 = Tensor::from_vec(c1, (bt, 1, 1), &dev)?.to_dtype(dt)?;
    let xt = (a.broadcast_mul(&c0)? + eps.broadcast_mul(&c1)?)?;
    let (x0, scores) = head.denoise(cond, &xt, &ts)?;
    // x̂₀ of each sample's positive anchor: (Bt, Nw·3).
    let idx = Tensor::from_vec(pos, (bt, 1, 1), &dev)?
        .broadcast_as((bt, 1, nw * 3))?
        .contiguous()?;
    let x0p = x0.gather(&idx, 1)?.squeeze(1)?;
    let mse = (x0p - gt)?.sqr()?.mean_all()?;
    let y = Tensor::from_vec(onehot, (bt, m), &dev)?.to_dtype(dt)?;
    let bce = ((softplus(&scores)? - (&scores * &y)?)?.sum_all()? / bt as f64)?;
    Ok((mse, bce))
}

/// The training-only read-outs of a batch's conditions (each `None` when off).
#[derive(Clone, Copy, Default)]
pub struct Readouts<'a> {
    pub plan: Option<&'a PlanProbe>,
    /// The target read-out and one label per tracking sample of the batch.
    pub target: Option<(&'a target::TargetProbe, &'a [target::TargetLabel])>,
}

/// Builds one left-padded batch, runs the LLM once, and computes
/// L = mean_b[MSE(x̂₀ of the positive anchor, τ_gt) + λ·Σ_i BCE(ŝ_i, s_i)] + α·CE(answer)
/// (SPEC §1: the BCE is summed over the M anchors, the MSE averaged over the Nw·3 values).
pub fn batch_loss(
    model: &TrackVla,
    bank: &FrameBank,
    track: &[&TrackItem],
    vqa: &[&VqaItem],
    opts: &TrainOptions,
    readouts: Readouts,
    rng: &mut impl Rng,
) -> Result<BatchLoss> {
    let Readouts {
        plan: probe,
        target,
    } = readouts;
    let head = model.action_head().ok_or(Error::NoActionHead)?;
    let llm = model.llm();
    let prompts = model.prompts();
    let eos = model.config.llm.eos_token_id;
    let dev = model.device().clone();

    // Per sample input embeddings (L_b, D); VQA samples carry their answer (teacher forcing).
    let mut seqs: Vec<Tensor> = Vec::new();
    let mut answers: Vec<(usize, Vec<u32>)> = Vec::new(); // (prompt len, answer ids + EOS)
    for it in track {
        let hist = &it.history[it.history.len().saturating_sub(model.config.history_frames)..];
        let p = prompts.track(hist.len(), &it.instruction)?;
        let coarse: Vec<&Tensor> = hist.iter().map(|i| &bank.coarse[*i]).collect();
        seqs.push(model.input_embeds(&p, &coarse, Some(&bank.fine[it.current]))?);
    }
    for it in vqa {
        let p = prompts.vqa(it.frames.len(), &it.question)?;
        let coarse: Vec<&Tensor> = it.frames.iter().map(|i| &bank.coarse[*i]).collect();
        let mut ids = encode_plain(prompts.tokenizer(), &it.answer)?;
        ids.push(eos);
        let e = model.input_embeds(&p, &coarse, None)?;
        let a = llm.embed(&ids[..ids.len() - 1])?;
        seqs.push(Tensor::cat(&[&e, &a], 0)?);
        answers.push((p.len(), ids));
    }
    // Tracking and VQA prompts differ a lot in length: one padded forward each.
    let vqa_seqs = seqs.split_off(track.len());
    let (h, _) = llm.forward_sequences(&seqs)?;
    let (hv, vpads) = llm.forward_sequences(&vqa_seqs)?;

    // Tracking: condition = last position of each tracking sample.
    let (mut track_loss, mut mse_v, mut bce_v, mut probe_v) = (None, 0f32, 0f32, 0f32);
    let (mut target_v, mut target_mae) = (0f32, 0f32);
    if !track.is_empty() {
        let h = h.ok_or_else(|| Error::Invalid("no tracking batch".into()))?;
        let l = h.dim(1)?;
        let cond = h.narrow(1, l - 1, 1)?.squeeze(1)?;
        let wps: Vec<&[[f32; 3]]> = track.iter().map(|t| t.waypoints.as_slice()).collect();
        let (mse, bce) = head_loss(head, &cond, &wps, opts, rng)?;
        mse_v = mse.to_dtype(DType::F32)?.to_scalar::<f32>()?;
        bce_v = bce.to_dtype(DType::F32)?.to_scalar::<f32>()?;
        let mut loss = (mse + (bce * opts.lambda)?)?.to_dtype(DType::F32)?;
        if let Some(p) = probe {
            let gt = normalised_plans(head, &wps, &dev, DType::F32)?;
            let aux = (p.forward(&cond)? - gt)?.sqr()?.mean_all()?;
            probe_v = aux.to_scalar::<f32>()?;
            loss = (loss + (aux * opts.plan_probe)?)?;
        }
        if let Some((tp, labels)) = target {
            if let Some(t) = tp.loss(&cond, labels)? {
                target_v = t.total.to_scalar::<f32>()?;
                target_mae = t.bearing_mae;
                loss = (loss + (t.total * opts.target_probe)?)?;
            }
        }
        track_loss = Some(loss);
    }

    // Text: cross-entropy of every answer token (EOS included).
    let mut text_loss = None;
    let mut text_v = 0f32;
    if let Some(hv) = hv {
        let mut rows = Vec::new();
        let mut targets = Vec::new();
        for (b, (plen, ids)) in answers.iter().enumerate() {
            let start = vpads[b] + plen - 1;
            rows.push(hv.get(b)?.narrow(0, start, ids.len())?);
            targets.extend_from_slice(ids);
        }
        let logits = llm.logits(&Tensor::cat(&rows, 0)?)?;
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let n = targets.len();
        let tgt = Tensor::from_vec(targets, (n, 1), &dev)?;
        let ce = logp.gather(&tgt, 1)?.neg()?.mean_all()?;
        text_v = ce.to_scalar::<f32>()?;
        text_loss = Some((ce * opts.alpha)?);
    }
    let total = match (track_loss, text_loss) {
        (Some(a), Some(b)) => (a + b)?,
        (Some(a), None) => a,
        (None, Some(b)) => b,
        (None, None) => return Err(Error::Invalid("empty batch".into())),
    };
    Ok(BatchLoss {
        total,
        track: mse_v + (opts.lambda as f32) * bce_v,
        mse: mse_v,
        bce: bce_v,
        text: text_v,
        probe: probe_v,
        target: target_v,
        target_bearing_mae: target_mae,
    })
}

/// AdamW over `vars` with the run's learning rate and weight decay.
fn adamw(vars: Vec<Var>, opts: &TrainOptions) -> Result<AdamW> {
    Ok(AdamW::new(
        vars,
        ParamsAdamW {
            lr: opts.lr,
            weight_decay: opts.weight_decay,
            ..Default::default()
        },
    )?)
}

/// The model's variables whose names pass `keep`, sorted by name.
pub fn vars_where(model: &TrackVla, keep: impl Fn(&str) -> bool) -> Result<Vec<(String, Var)>> {
    let map = model
        .var_map()
        .ok_or_else(|| Error::Invalid("training needs a model built from variables".into()))?;
    let data = map
        .data()
        .lock()
        .map_err(|_| Error::Invalid("variable map poisoned".into()))?;
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(k, _)| keep(k))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}

/// Variables the optimiser updates: everything but the frozen vision tower and the anchors.
pub fn trainable_vars(model: &TrackVla) -> Result<Vec<(String, Var)>> {
    vars_where(model, |k| {
        !k.starts_with(pretrain::TOWER_PREFIX) && !k.ends_with("action_head.anchors")
    })
}

/// Replaces the head's anchors `(M, Nw, 3)` by `centres` (e.g. from [`kmeans::kmeans_pp`]).
pub fn set_anchors(model: &TrackVla, centres: &[Vec<f32>]) -> Result<()> {
    let cfg = model
        .config
        .action_head
        .as_ref()
        .ok_or(Error::NoActionHead)?;
    let (m, nw) = (cfg.num_anchors, cfg.num_waypoints);
    if centres.len() != m || centres.iter().any(|c| c.len() != nw * 3) {
        return Err(Error::Invalid(format!("need {m} anchors of {nw}x3 values")));
    }
    let flat: Vec<f32> = centres.iter().flatten().copied().collect();
    let (_, var) = anchors_var(model)?;
    let t = Tensor::from_vec(flat, (m, nw, 3), model.device())?.to_dtype(var.dtype())?;
    var.set(&t)?;
    Ok(())
}

/// Sets the anchors from a checkpoint file (`trackvla train --keep-anchors`):
/// the tensor of the same name and shape, else an error.
pub fn load_anchors(model: &TrackVla, file: &std::path::Path) -> Result<()> {
    pretrain::load_vars(file, &[anchors_var(model)?], true).map(|_| ())
}

/// The action head's anchors variable, with its checkpoint name.
fn anchors_var(model: &TrackVla) -> Result<(String, Var)> {
    const NAME: &str = "model.action_head.anchors";
    let map = model
        .var_map()
        .ok_or_else(|| Error::Invalid("anchors can be set only on variables".into()))?;
    let data = map
        .data()
        .lock()
        .map_err(|_| Error::Invalid("variable map poisoned".into()))?;
    let var = data
        .get(NAME)
        .ok_or_else(|| Error::Invalid("the model has no anchors variable".into()))?;
    Ok((NAME.to_string(), var.clone()))
}

/// One logged step.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LogRow {
    pub step: usize,
    pub lr: f64,
    pub loss: f32,
    pub track: f32,
    pub mse: f32,
    pub bce: f32,
    pub text: f32,
    /// MSE of the plan read-out (0 without one).
    pub probe: f32,
    /// Loss of the target read-out and its bearing MAE (0 without one).
    pub target: f32,
    pub target_bearing_mae: f32,
    pub secs: f64,
}

/// Runs `opts.steps` AdamW steps over the samples (or until `deadline`),
/// calling `on_step` after each; returns the log.
pub fn train(
    model: &TrackVla,
    bank: &FrameBank,
    track: &[TrackItem],
    vqa: &[VqaItem],
    opts: &TrainOptions,
    deadline: Option<std::time::Instant>,
    on_step: impl FnMut(&LogRow),
) -> Result<Vec<LogRow>> {
    train_targeted(model, bank, track, &[], vqa, opts, deadline, on_step)
}

/// [`train`] with the target read-out: `targets` holds one label per
/// tracking sample (used when `opts.target_probe` > 0; must then match
/// `track` in length).
#[allow(clippy::too_many_arguments)]
pub fn train_targeted(
    model: &TrackVla,
    bank: &FrameBank,
    track: &[TrackItem],
    targets: &[target::TargetLabel],
    vqa: &[VqaItem],
    opts: &TrainOptions,
    deadline: Option<std::time::Instant>,
    mut on_step: impl FnMut(&LogRow),
) -> Result<Vec<LogRow>> {
    if opts.target_probe > 0.0 && targets.len() != track.len() {
        return Err(Error::Invalid(format!(
            "{} target labels for {} tracking samples",
            targets.len(),
            track.len()
        )));
    }
    let mut vars: Vec<Var> = trainable_vars(model)?.into_iter().map(|(_, v)| v).collect();
    let probe = match opts.plan_probe > 0.0 {
        true => {
            let nw = model
                .config
                .action_head
                .as_ref()
                .ok_or(Error::NoActionHead)?
                .num_waypoints;
            Some(PlanProbe::new(
                model.config.llm.hidden_size,
                nw * 3,
                model.device(),
            )?)
        }
        false => None,
    };
    vars.extend(probe.iter().flat_map(PlanProbe::vars));
    let tprobe = match opts.target_probe > 0.0 {
        true => Some(
            target::TargetProbe::new(model.config.llm.hidden_size, model.device())?
                .with_depth_weight(opts.target_depth_weight),
        ),
        false => None,
    };
    vars.extend(tprobe.iter().flat_map(target::TargetProbe::vars));
    let mut opt = adamw(vars, opts)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    let t0 = std::time::Instant::now();
    let mut log = Vec::new();
    for step in 0..opts.steps.min(opts.stop_after.unwrap_or(usize::MAX)) {
        if deadline.is_some_and(|d| std::time::Instant::now() >= d) {
            tracing::warn!(step, "time budget reached; stopping early");
            break;
        }
        let lr = lr_at(opts, step);
        opt.set_learning_rate(lr);
        let ti: Vec<usize> = (0..opts.batch_track.min(track.len()))
            .map(|_| rng.random_range(0..track.len()))
            .collect();
        let tb: Vec<&TrackItem> = ti.iter().map(|&i| &track[i]).collect();
        let tl: Vec<target::TargetLabel> = match &tprobe {
            Some(_) => ti.iter().map(|&i| targets[i]).collect(),
            None => Vec::new(),
        };
        let vb: Vec<&VqaItem> = (0..opts.batch_vqa.min(vqa.len()))
            .map(|_| &vqa[rng.random_range(0..vqa.len())])
            .collect();
        let tgt = tprobe.as_ref().map(|p| (p, tl.as_slice()));
        let readouts = Readouts {
            plan: probe.as_ref(),
            target: tgt,
        };
        let l = batch_loss(model, bank, &tb, &vb, opts, readouts, &mut rng)?;
        opt.backward_step(&l.total)?;
        let row = LogRow {
            step,
            lr,
            loss: l.total.to_scalar::<f32>()?,
            track: l.track,
            mse: l.mse,
            bce: l.bce,
            text: l.text,
            probe: l.probe,
            target: l.target,
            target_bearing_mae: l.target_bearing_mae,
            secs: t0.elapsed().as_secs_f64(),
        };
        if !row.loss.is_finite() {
            return Err(Error::Invalid(format!("loss diverged at step {step}")));
        }
        on_step(&row);
        log.push(row);
    }
    Ok(log)
}

/// Offline agreement of the model with the expert on held-out tracking
/// samples, through the inference path (`track_batch`, ε = 0). Much cheaper
/// than closed-loop evaluation, so it can judge a run as soon as it ends.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Validation {
    pub samples: usize,
    /// Share of samples whose chosen anchor is the one nearest the expert plan.
    pub anchor_acc: f64,
    /// Mean L2 error (m) of the last waypoint, model vs expert.
    pub final_err_m: f64,
    /// The same for the best constant plan (the mean expert plan): the bar to beat.
    pub const_final_err_m: f64,
    /// The same for the denoised trajectory of the anchor nearest the expert
    /// plan: the regression's error with a perfect classifier.
    pub positive_final_err_m: f64,
    /// Share of samples where the model's last waypoint turns to the same
    /// side as the expert's (expert |y| > 0.3 m only).
    pub side_acc: f64,
    /// How much of the expert's lateral offset (last waypoint y) is linearly
    /// in the condition (the LLM's last hidden state): ridge R² over two folds
    /// of alternating blocks of 20 samples (≈ 10 s of an episode each; the
    /// same episodes appear in both folds). 0 with fewer than 10 per fold.
    /// Tells a condition without the target's position (the LLM's fault)
    /// from a head that does not use it.
    pub cond_r2_lateral: f64,
    /// Mean absolute error (rad) of the chosen plan's heading at its middle
    /// waypoint: what a follower that mostly turns to face the target
    /// (pure pursuit on a short plan steers by θ) gets right or wrong.
    pub heading_err_rad: f64,
    /// The same for the best constant (the plans' mean heading there).
    pub const_heading_err_rad: f64,
    /// As `cond_r2_lateral`, for that heading.
    pub cond_r2_heading: f64,
}

/// One inference-path step (zero noise) for each of `items`, in one batch.
pub(crate) fn track_items(
    model: &TrackVla,
    bank: &FrameBank,
    items: &[&TrackItem],
) -> Result<Vec<crate::model::TrackOutput>> {
    let hists: Vec<Vec<crate::model::FrameTokens>> = items
        .iter()
        .map(|it| it.history.iter().map(|i| bank.tokens(*i)).collect())
        .collect::<Result<_>>()?;
    let currents: Vec<crate::model::FrameTokens> = items
        .iter()
        .map(|it| bank.tokens(it.current))
        .collect::<Result<_>>()?;
    let reqs: Vec<crate::model::TrackRequest> = items
        .iter()
        .zip(hists.iter().zip(&currents))
        .map(|(it, (h, c))| crate::model::TrackRequest {
            history: h,
            current: c,
            instruction: &it.instruction,
            noise: crate::model::Noise::Zero,
        })
        .collect();
    model.track_batch(&reqs)
}

/// A step's condition (the LLM's last hidden state) as ridge features, a
/// trailing 1 appended for the intercept.
pub(crate) fn condition_features(out: &crate::model::TrackOutput) -> Result<Vec<f64>> {
    let mut c: Vec<f64> = out
        .last_hidden
        .to_dtype(DType::F32)?
        .to_vec1::<f32>()?
        .into_iter()
        .map(f64::from)
        .collect();
    c.push(1.0);
    Ok(c)
}

/// Runs [`Validation`] over `items` in batches of `batch`.
pub fn validate(
    model: &TrackVla,
    bank: &FrameBank,
    items: &[TrackItem],
    batch: usize,
) -> Result<Validation> {
    let head = model.action_head().ok_or(Error::NoActionHead)?;
    let anchors: Vec<Vec<[f32; 3]>> = head
        .anchors()
        .to_dtype(DType::F32)?
        .to_vec3::<f32>()?
        .into_iter()
        .map(|a| a.into_iter().map(|w| [w[0], w[1], w[2]]).collect())
        .collect();
    let n = items.len();
    if n == 0 {
        return Ok(Validation::default());
    }
    let last = |w: &[[f32; 3]]| w.last().copied().unwrap_or([0.0; 3]);
    let mut hit = 0usize;
    let (mut pred, mut truth) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let (mut conds, mut lateral) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let (mut heading, mut heading_pred) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let mid = |w: &[[f32; 3]]| w.get(w.len() / 2).copied().unwrap_or([0.0; 3]);
    let mut perr = 0f64;
    let refs: Vec<&TrackItem> = items.iter().collect();
    for chunk in refs.chunks(batch.max(1)) {
        for (it, out) in chunk.iter().zip(track_items(model, bank, chunk)?) {
            conds.push(condition_features(&out)?);
            lateral.push(last(&it.waypoints)[1] as f64);
            heading.push(mid(&it.waypoints)[2] as f64);
            heading_pred.push(mid(&out.best)[2] as f64);
            let pos = nearest_anchor(&anchors, &it.waypoints);
            if out.best_index == pos {
                hit += 1;
            }
            let trajs = out.trajectories.to_dtype(DType::F32)?.to_vec3::<f32>()?;
            if let Some(w) = trajs.get(pos).and_then(|t| t.last()) {
                let g = last(&it.waypoints);
                perr += xy_dist(w, &g) as f64;
            }
            let p = last(&out.best);
            pred.push([p[0] as f64, p[1] as f64]);
            truth.push(last(&it.waypoints));
        }
    }
    let (err, cerr, side_acc) = endpoint_scores(&pred, &truth);
    // Alternate blocks of 20 consecutive samples (≈ 10 s of an episode).
    let cond_r2 = |y: &[f64]| -> Result<f64> {
        let fold = |k: usize| -> (Vec<Vec<f64>>, Vec<f64>) {
            (0..n)
                .filter(|i| (i / 20) % 2 == k)
                .map(|i| (conds[i].clone(), y[i]))
                .unzip()
        };
        let ((mut xa, ya), (mut xb, yb)) = (fold(0), fold(1));
        if xa.len().min(xb.len()) < 10 {
            return Ok(0.0);
        }
        // Features standardised on the fitting fold, so the penalty (strong:
        // a few hundred samples of a 128+-wide state) does not erase
        // informative directions of small variance.
        standardise(&mut xa, &mut xb);
        crate::train::pretrain::ridge_r2((&xa, &ya), (&xb, &yb), 0.1)
    };
    let cond_r2_lateral = cond_r2(&lateral)?;
    let cond_r2_heading = cond_r2(&heading)?;
    let mean_heading = heading.iter().sum::<f64>() / n as f64;
    let ang = |a: f64, b: f64| crate::control::wrap_angle((a - b) as f32).abs() as f64;
    let heading_err_rad = heading_pred
        .iter()
        .zip(&heading)
        .map(|(p, g)| ang(*p, *g))
        .sum::<f64>()
        / n as f64;
    let const_heading_err_rad =
        heading.iter().map(|g| ang(mean_heading, *g)).sum::<f64>() / n as f64;
    Ok(Validation {
        samples: n,
        anchor_acc: hit as f64 / n as f64,
        final_err_m: err,
        const_final_err_m: cerr,
        positive_final_err_m: perr / n as f64,
        side_acc,
        cond_r2_lateral,
        heading_err_rad,
        const_heading_err_rad,
        cond_r2_heading,
    })
}

/// Last-waypoint scores of predicted (x, y) against the expert plans' last
/// waypoints: (mean error m, mean error of the best constant — the plans'
/// mean — m, share of turns (|y| > 0.3 m) predicted on the right side).
pub fn endpoint_scores(pred: &[[f64; 2]], truth: &[[f32; 3]]) -> (f64, f64, f64) {
    let n = truth.len().max(1) as f64;
    let mean = truth.iter().fold([0f64; 2], |m, g| {
        [m[0] + g[0] as f64 / n, m[1] + g[1] as f64 / n]
    });
    let (mut err, mut cerr, mut side, mut sided) = (0f64, 0f64, 0usize, 0usize);
    for (p, g) in pred.iter().zip(truth) {
        let (gx, gy) = (g[0] as f64, g[1] as f64);
        err += (p[0] - gx).hypot(p[1] - gy);
        cerr += (mean[0] - gx).hypot(mean[1] - gy);
        if gy.abs() > 0.3 {
            sided += 1;
            if p[1].signum() == gy.signum() {
                side += 1;
            }
        }
    }
    (err / n, cerr / n, side as f64 / sided.max(1) as f64)
}

/// Scales every column but the last (the intercept) of `fit` to zero mean and
/// unit variance, and applies the same map to `other`.
pub(crate) fn standardise(fit: &mut [Vec<f64>], other: &mut [Vec<f64>]) {
    let (n, d) = (fit.len().max(1) as f64, fit.first().map_or(0, |r| r.len()));
    for j in 0..d.saturating_sub(1) {
        let mean = fit.iter().map(|r| r[j]).sum::<f64>() / n;
        let var = fit.iter().map(|r| (r[j] - mean).powi(2)).sum::<f64>() / n;
        let sd = var.sqrt().max(1e-9);
        for r in fit.iter_mut().chain(other.iter_mut()) {
            r[j] = (r[j] - mean) / sd;
        }
    }
}

/// Held-out recognition accuracy: exact match of the greedy answer, overall
/// and per question (colour words of a question folded into a template).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct VqaAccuracy {
    pub questions: usize,
    pub accuracy: f64,
    /// (question template, count, accuracy), sorted by template.
    pub per_question: Vec<(String, usize, f64)>,
}

impl std::fmt::Display for VqaAccuracy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} questions, accuracy {:.3}",
            self.questions, self.accuracy
        )?;
        for (q, n, acc) in &self.per_question {
            write!(f, "\n  {acc:.3} ({n:4}) {q}")?;
        }
        Ok(())
    }
}

/// Runs every item of `items` through [`TrackVla::vqa`] on the cached tokens.
pub fn vqa_accuracy(model: &TrackVla, bank: &FrameBank, items: &[VqaItem]) -> Result<VqaAccuracy> {
    let colours: Vec<&str> = crate::sim::people::NamedColor::ALL
        .iter()
        .map(|c| c.name())
        .collect();
    let mut per: std::collections::BTreeMap<String, (usize, usize)> = Default::default();
    let mut hits = 0usize;
    for it in items {
        let frames: Vec<crate::model::FrameTokens> = it
            .frames
            .iter()
            .map(|i| bank.tokens(*i))
            .collect::<Result<_>>()?;
        let out = model.vqa(&frames, &it.question)?;
        let ok = out.answer.trim().eq_ignore_ascii_case(it.answer.trim());
        hits += ok as usize;
        let template = it
            .question
            .split(' ')
            .map(|w| if colours.contains(&w) { "<colour>" } else { w })
            .collect::<Vec<_>>()
            .join(" ");
        let e = per.entry(template).or_default();
        e.0 += 1;
        e.1 += ok as usize;
    }
    Ok(VqaAccuracy {
        questions: items.len(),
        accuracy: hits as f64 / items.len().max(1) as f64,
        per_question: per
            .into_iter()
            .map(|(q, (n, k))| (q, n, k as f64 / n.max(1) as f64))
            .collect(),
    })
}

/// Diagnostic ceiling: held-out error (m) of waypoint `wp` predicted by ridge
/// regressions from [`label_features`] (the renderer's labels of the nearest
/// person now and `lags` frames back), and of the best constant; tells how
/// much of the plan a frame-reading model can predict.
pub fn label_ridge_final_err(
    train: (&[TrackItem], &[pretrain::FrameLabels]),
    held_out: (&[TrackItem], &[pretrain::FrameLabels]),
    lags: &[usize],
    wp: usize,
) -> Result<(f64, f64)> {
    let feats = |it: &TrackItem, labels: &[pretrain::FrameLabels]| label_features(it, labels, lags);
    let xt: Vec<Vec<f64>> = train.0.iter().map(|it| feats(it, train.1)).collect();
    let xv: Vec<Vec<f64>> = held_out.0.iter().map(|it| feats(it, held_out.1)).collect();
    let at = |it: &TrackItem| it.waypoints.get(wp).copied().unwrap_or([0.0; 3]);
    let mut pred = vec![[0f64; 2]; xv.len()];
    for c in 0..2 {
        let yt: Vec<f64> = train.0.iter().map(|it| at(it)[c] as f64).collect();
        let w = pretrain::ridge_fit(&xt, &yt, 1e-3)?;
        for (p, x) in pred.iter_mut().zip(&xv) {
            p[c] = x.iter().zip(&w).map(|(a, b)| a * b).sum();
        }
    }
    let truth: Vec<[f32; 3]> = held_out.0.iter().map(at).collect();
    let (err, cerr, _) = endpoint_scores(&pred, &truth);
    Ok((err, cerr))
}

/// Diagnostic ceiling: held-out R² of each plan value (x, y, θ) of waypoint
/// `wp` predicted by ridge regressions from [`label_features`] of the
/// current frame; tells which part of the teacher's plan a frame reader can learn.
pub fn label_ridge_r2(
    train: (&[TrackItem], &[pretrain::FrameLabels]),
    held_out: (&[TrackItem], &[pretrain::FrameLabels]),
    wp: usize,
) -> Result<[f64; 3]> {
    let xs = |(items, labels): (&[TrackItem], &[pretrain::FrameLabels])| -> Vec<Vec<f64>> {
        items
            .iter()
            .map(|it| label_features(it, labels, &[]))
            .collect()
    };
    let (xt, xv) = (xs(train), xs(held_out));
    let ys = |items: &[TrackItem], c: usize| -> Vec<f64> {
        items
            .iter()
            .map(|it| it.waypoints.get(wp).map_or(0.0, |w| w[c] as f64))
            .collect()
    };
    let mut r2 = [0f64; 3];
    for (c, r) in r2.iter_mut().enumerate() {
        *r = pretrain::ridge_r2((&xt, &ys(train.0, c)), (&xv, &ys(held_out.0, c)), 1e-3)?;
    }
    Ok(r2)
}

/// The renderer's labels of the nearest person (seen, bearing, ln depth and
/// their squares and products) in the current frame and `lags` frames back,
/// then a constant 1: what a perfect frame reader knows about the target.
pub fn label_features(
    it: &TrackItem,
    labels: &[pretrain::FrameLabels],
    lags: &[usize],
) -> Vec<f64> {
    let mut f = Vec::new();
    let mut push = |i: usize| {
        let g = labels
            .get(i)
            .and_then(|l| l.global.get(pretrain::NEAREST..pretrain::NEAREST + 3));
        let (s, b, d) = g.map_or((0.0, 0.0, 0.0), |g| (g[0] as f64, g[1] as f64, g[2] as f64));
        f.extend([s, b, d, b * b, b * d, d * d]);
    };
    push(it.current);
    for &k in lags {
        let j = it.history.len().saturating_sub(1 + k);
        push(it.history.get(j).copied().unwrap_or(it.current));
    }
    f.push(1.0);
    f
}

/// Diagnostic: trains only the action head (fresh optimiser, SPEC §1 loss)
/// on conditions made of [`label_features`] (zero-padded to the LLM width)
/// instead of the LLM's hidden state, then returns the held-out
/// (side accuracy, last-waypoint error m, best-constant error m). Tells
/// whether the head can learn to steer from a perfect, tiny condition.
pub fn head_probe(
    model: &TrackVla,
    train: (&[TrackItem], &[pretrain::FrameLabels]),
    held_out: (&[TrackItem], &[pretrain::FrameLabels]),
    opts: &TrainOptions,
    mut on_step: impl FnMut(usize, f32, f32),
) -> Result<(f64, f64, f64)> {
    let head = model.action_head().ok_or(Error::NoActionHead)?;
    let d = model.config.llm.hidden_size;
    let dev = model.device().clone();
    let lags = [3usize, 10];
    let cond_of = |items: &[&TrackItem], labels: &[pretrain::FrameLabels]| -> Result<Tensor> {
        let mut v = vec![0f32; items.len() * d];
        for (b, it) in items.iter().enumerate() {
            for (k, x) in label_features(it, labels, &lags)
                .into_iter()
                .enumerate()
                .take(d)
            {
                v[b * d + k] = x as f32;
            }
        }
        Ok(Tensor::from_vec(v, (items.len(), d), &dev)?)
    };
    let vars: Vec<Var> = vars_where(model, |k| {
        k.contains("action_head.") && !k.ends_with("action_head.anchors")
    })?
    .into_iter()
    .map(|(_, v)| v)
    .collect();
    let mut opt = adamw(vars, opts)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    for step in 0..opts.steps {
        opt.set_learning_rate(lr_at(opts, step));
        let tb: Vec<&TrackItem> = (0..opts.batch_track.min(train.0.len()))
            .map(|_| &train.0[rng.random_range(0..train.0.len())])
            .collect();
        let cond = cond_of(&tb, train.1)?;
        let wps: Vec<&[[f32; 3]]> = tb.iter().map(|t| t.waypoints.as_slice()).collect();
        let (mse, bce) = head_loss(head, &cond, &wps, opts, &mut rng)?;
        let total = (&mse + (&bce * opts.lambda)?)?;
        opt.backward_step(&total)?;
        on_step(
            step,
            mse.to_dtype(DType::F32)?.to_scalar::<f32>()?,
            bce.to_dtype(DType::F32)?.to_scalar::<f32>()?,
        );
    }
    let items: Vec<&TrackItem> = held_out.0.iter().collect();
    let cfg = head.config();
    let (mut pred, mut truth) = (Vec::new(), Vec::new());
    for chunk in items.chunks(32) {
        let cond = cond_of(chunk, held_out.1)?;
        let noise = Tensor::zeros(
            (chunk.len(), cfg.num_anchors, cfg.num_waypoints, 3),
            cond.dtype(),
            &dev,
        )?;
        let out = head.sample(&cond, &noise)?;
        for (b, it) in chunk.iter().enumerate() {
            let plan = out
                .trajectories
                .get(b)?
                .get(out.best[b])?
                .to_dtype(DType::F32)?
                .to_vec2::<f32>()?;
            let p = plan.last().map_or([0.0; 2], |w| [w[0] as f64, w[1] as f64]);
            pred.push(p);
            truth.push(it.waypoints.last().copied().unwrap_or([0.0; 3]));
        }
    }
    let (err, cerr, side) = endpoint_scores(&pred, &truth);
    Ok((side, err, cerr))
}

#[cfg(test)]
mod ceiling_tests {
    use super::*;

    /// Items whose last waypoint is a function of the nearest person's
    /// bearing and depth (or not), and their labels.
    fn items(n: usize, signal: bool) -> (Vec<TrackItem>, Vec<pretrain::FrameLabels>) {
        let mut items = Vec::new();
        let mut labels = Vec::new();
        for i in 0..n {
            let b = ((i * 37) % 101) as f32 / 50.0 - 1.0;
            let d = ((i * 13) % 29) as f32 / 29.0;
            let mut global = vec![0f32; pretrain::GLOBAL];
            global[pretrain::NEAREST..pretrain::NEAREST + 3].copy_from_slice(&[1.0, b, d]);
            labels.push(pretrain::FrameLabels {
                cover: vec![],
                who: vec![],
                global,
            });
            let (x, y) = if signal {
                (1.0 + d, 2.0 * b)
            } else {
                (
                    ((i * 7) % 11) as f32 / 5.0,
                    ((i * 5) % 13) as f32 / 6.0 - 1.0,
                )
            };
            items.push(TrackItem {
                history: vec![],
                current: i,
                instruction: String::new(),
                waypoints: vec![[x, y, 0.0]; 10],
            });
        }
        (items, labels)
    }

    #[test]
    fn label_ridge_predicts_a_function_of_the_labels_and_not_noise() {
        let (ti, tl) = items(120, true);
        let (vi, vl) = items(40, true);
        let (e, c) = label_ridge_final_err((&ti, &tl), (&vi, &vl), &[3], 9).unwrap();
        assert!(e < 0.1 && c > 0.5, "signal: ridge {e} constant {c}");
        let (ti, tl) = items(120, false);
        let (vi, vl) = items(40, false);
        let (e, c) = label_ridge_final_err((&ti, &tl), (&vi, &vl), &[3], 9).unwrap();
        assert!(e > 0.8 * c, "noise: ridge {e} constant {c}");
    }

    #[test]
    fn plan_value_r2_tells_predictable_values_from_noise() {
        let (ti, tl) = items(120, true);
        let (vi, vl) = items(40, true);
        let r2 = label_ridge_r2((&ti, &tl), (&vi, &vl), 9).unwrap();
        assert!(r2[0] > 0.95 && r2[1] > 0.95, "signal: {r2:?}");
        let (ti, tl) = items(120, false);
        let (vi, vl) = items(40, false);
        let r2 = label_ridge_r2((&ti, &tl), (&vi, &vl), 9).unwrap();
        // (x, y) of the noise items are index patterns a quadratic in (b, d)
        // explains only partly; θ is constant there.
        assert!(r2[0] < 0.5 && r2[1] < 0.5, "noise: {r2:?}");
    }
}

#[cfg(test)]
mod choice_tests {
    use super::*;
    use pretrain::{FrameLabels, PersonLabel};

    fn labels(people: &[f32]) -> FrameLabels {
        let who = people
            .iter()
            .map(|&depth| {
                Some(PersonLabel {
                    shirt: 1,
                    pants: 2,
                    man: false,
                    depth,
                })
            })
            .chain([None])
            .collect();
        FrameLabels {
            cover: vec![0.0; people.len() + 1],
            who,
            global: vec![],
        }
    }

    #[test]
    fn crowded_frames_are_repeated_and_the_rest_kept_once() {
        // Frame 0: nobody; 1: one person over two cells; 2: two look-alikes.
        let l = vec![labels(&[]), labels(&[2.0, 2.0]), labels(&[2.0, 3.0])];
        let item = |current: usize| TrackItem {
            history: vec![0],
            current,
            instruction: format!("item {current}"),
            waypoints: vec![[current as f32, 0.0, 0.0]],
        };
        let track = vec![item(0), item(1), item(2), item(7)];
        let (out, chosen) = repeat_choice_samples(&track, &l, 3);
        assert_eq!(chosen, 1);
        let names: Vec<usize> = out.iter().map(|t| t.current).collect();
        assert_eq!(names, vec![0, 1, 2, 2, 2, 7]);
        let (same, counted) = repeat_choice_samples(&track, &l, 1);
        assert_eq!((same.len(), counted), (4, 1));
    }

    #[test]
    fn plan_extent_tails_are_the_outer_quantiles() {
        // Extents 0, 1, …, 99 m in a shuffled order, one sample without waypoints.
        let item = |x: f32| TrackItem {
            history: vec![],
            current: 0,
            instruction: String::new(),
            waypoints: vec![[0.0, 0.0, 0.0], [x, 0.5, 0.1]],
        };
        let mut track: Vec<TrackItem> = (0..100).map(|i| item(((i * 37) % 100) as f32)).collect();
        track.push(TrackItem {
            waypoints: vec![],
            ..item(0.0)
        });
        let tails = plan_extent_tails(&track, 0.2);
        assert_eq!(tails, Some((19.0, 80.0)));
        let Some(t) = tails else { return };
        let n = track.iter().filter(|i| in_extent_tails(i, t)).count();
        assert_eq!(n, 40);
        assert!(!in_extent_tails(&item(50.0), t));
        assert!(in_extent_tails(&item(-1.0), t));
        assert_eq!(plan_extent_tails(&track, 0.5), None);
        assert_eq!(plan_extent_tails(&[], 0.2), None);
    }
}

#[cfg(test)]
mod plan_probe_tests {
    use super::*;
    use candle_core::Device;

    /// The read-out learns a linear plan code and, once it is non-zero,
    /// passes a gradient back into the condition (the LLM's last state).
    #[test]
    fn plan_probe_learns_and_feeds_the_condition() -> Result<()> {
        let dev = Device::Cpu;
        let (b, d, out) = (16usize, 6usize, 4usize);
        let c: Vec<f32> = (0..b * d)
            .map(|i| ((i * 7919) % 97) as f32 / 48.0 - 1.0)
            .collect();
        let cond = Var::from_vec(c, (b, d), &dev)?;
        let w_true: Vec<f32> = (0..d * out)
            .map(|i| ((i * 31) % 11) as f32 / 5.0 - 1.0)
            .collect();
        let target = cond
            .as_tensor()
            .matmul(&Tensor::from_vec(w_true, (d, out), &dev)?)?
            .detach();
        let probe = PlanProbe::new(d, out, &dev)?;
        let mut opt = adamw(
            probe.vars(),
            &TrainOptions {
                lr: 0.05,
                ..Default::default()
            },
        )?;
        let mse = |p: &PlanProbe| -> Result<Tensor> {
            Ok((p.forward(cond.as_tensor())? - &target)?
                .sqr()?
                .mean_all()?)
        };
        let first = mse(&probe)?.to_scalar::<f32>()?;
        for _ in 0..400 {
            opt.backward_step(&mse(&probe)?)?;
        }
        let loss = mse(&probe)?;
        let last = loss.to_scalar::<f32>()?;
        assert!(last < 0.02 * first, "probe MSE {first} -> {last}");
        // A probe that does not fit yet pushes the condition.
        let shifted = (target.clone() + 1.0)?;
        let l = (probe.forward(cond.as_tensor())? - shifted)?
            .sqr()?
            .mean_all()?;
        let g = l.backward()?;
        let gc = g
            .get(cond.as_tensor())
            .ok_or_else(|| Error::Invalid("no gradient for the condition".into()))?;
        assert!(gc.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        Ok(())
    }
}
