//! The stages of a `trackvla train` run, in order: collect
//! ([`gather`](crate::train::gather)), pre-train the tower, build the
//! trained model, encode the frames, set the anchors, draw the samples and
//! fit ([`fit`](crate::train::fit)), save, evaluate and write the record
//! ([`report`](crate::train::report)). [`run`] is that sequence; each stage
//! reads the checked [`TrainPlan`].

use std::io::Write;
use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::config::TrackVlaConfig;
use crate::model::loader::load_for_training;
use crate::model::TrackVla;
use crate::progress::bar as progress;
use crate::sim::people::NamedColor;
use crate::train::data::{encode_frames, Collected};
use crate::train::gather::{self, Collector, Gathered};
use crate::train::plan::{PretrainPlan, TrainPlan};
use crate::train::pretrain::{copy_tower, pretrain_tower, PretrainOptions, PretrainRow};
use crate::train::{fit, kmeans, load_anchors, plot::plot_pretrain, report, set_anchors, vocab};
use crate::train::{trainable_vars, FrameBank, TrackItem};

/// The model being trained, its tokenizer and its config.
pub struct Trainee {
    pub model: TrackVla,
    /// The tokenizer saved with every checkpoint.
    pub tok_json: String,
    /// The trained architecture (the run's vocabulary, normalisation and
    /// history window).
    pub cfg: TrackVlaConfig,
}

/// The aggregate with its tokens: training and held-out samples and banks.
pub struct Encoded {
    pub data: Collected,
    pub val: Collected,
    pub bank: FrameBank,
    pub val_bank: FrameBank,
    /// The tracking samples before the extra episodes' (the first ones of
    /// `data`): the head's normalisation and anchors are fitted on these.
    pub aggregate_track: usize,
}

/// Measurements hooked into a run by `trackvla train-diag`; the recipe runs
/// with `()`, which measures nothing.
pub trait Probes {
    /// After the encoding, before the anchors: may rewrite the tokens;
    /// `Break` ends the run there (nothing is trained or saved).
    fn encoded(
        &mut self,
        _plan: &TrainPlan,
        _trainee: &Trainee,
        _enc: &mut Encoded,
    ) -> anyhow::Result<ControlFlow<()>> {
        Ok(ControlFlow::Continue(()))
    }

    /// After the final evaluation: entries added to `train_meta.json`.
    fn trained(
        &mut self,
        _plan: &TrainPlan,
        _trainee: &Trainee,
        _enc: &Encoded,
    ) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
        Ok(serde_json::Map::new())
    }
}

impl Probes for () {}

/// Runs the recipe of `plan`, with `probes` hooked in.
pub fn run(plan: &TrainPlan, probes: &mut dyn Probes) -> anyhow::Result<()> {
    let t_start = Instant::now();
    let collector = gather::collector(plan)?;
    let gathered = gather::gather(plan, &collector, t_start)?;
    std::fs::create_dir_all(&plan.out)?;
    let pre_rows = match &plan.pretrain {
        Some(p) => pretrain(plan, p, &collector.model, &gathered.data)?,
        None => Vec::new(),
    };
    let trainee = build_trainee(plan, &collector, &gathered)?;
    drop(collector);
    let mut enc = encode(plan, &trainee, gathered)?;
    if probes.encoded(plan, &trainee, &mut enc)?.is_break() {
        return Ok(());
    }
    let tower = report::tower_report(&trainee.cfg, &enc)?;
    anchors(plan, &trainee.model, &enc.data.track[..enc.aggregate_track])?;
    let mut checks = fit::Checks::new(plan)?;
    checks.validate(0, &trainee, &enc)?;
    let draw = fit::draw(plan, &enc.data)?;
    let rows = fit::fit(plan, &trainee, &enc, &draw, &mut checks, t_start)?;
    fit::save(plan, &trainee, &rows, &mut checks)?;
    let eval = report::evaluate(&trainee.model, &enc)?;
    let probed = probes.trained(plan, &trainee, &enc)?;
    let record = report::Record {
        plan,
        enc: &enc,
        eval: &eval,
        tower: &tower,
        pre_rows: &pre_rows,
        rows: &rows,
        draw: &draw,
        t_start,
    };
    report::write_meta(&record, probed)
}

/// A stage's step-by-step record: its progress bar, whose message is
/// renewed every 10th step, and its JSON-lines log, flushed every row (a
/// stopped run keeps its log).
pub(crate) struct StepLog {
    bar: indicatif::ProgressBar,
    log: std::io::BufWriter<std::fs::File>,
}

impl StepLog {
    /// A bar of `steps` steps named `stage`, and the log at `path`.
    pub(crate) fn create(
        path: &std::path::Path,
        steps: usize,
        stage: &str,
    ) -> anyhow::Result<Self> {
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        Ok(Self {
            bar: progress(steps, stage, "steps"),
            log: std::io::BufWriter::new(file),
        })
    }

    /// Records `row`, the one of `step`; `message` makes the bar's message.
    pub(crate) fn row(
        &mut self,
        step: usize,
        row: &impl serde::Serialize,
        message: impl FnOnce() -> String,
    ) {
        self.bar.inc(1);
        if step.is_multiple_of(10) {
            self.bar.set_message(message());
        }
        if let Ok(s) = serde_json::to_string(row) {
            let _ = writeln!(self.log, "{s}");
            let _ = self.log.flush();
        }
    }

    /// Ends the bar and flushes the log.
    pub(crate) fn finish(mut self) -> anyhow::Result<()> {
        self.bar.finish();
        self.log.flush()?;
        Ok(())
    }
}

/// Pre-trains the collector's vision tower on the collected frames (then
/// frozen); writes `pretrain_log.jsonl` and `pretrain_loss.png`.
fn pretrain(
    plan: &TrainPlan,
    p: &PretrainPlan,
    tower: &TrackVla,
    data: &Collected,
) -> anyhow::Result<Vec<PretrainRow>> {
    let popts = PretrainOptions {
        steps: p.steps,
        batch: p.batch,
        lr: p.lr,
        seed: plan.seed,
        ..Default::default()
    };
    let deadline = Instant::now() + Duration::from_secs_f64(p.minutes * 60.0);
    let mut log = StepLog::create(&plan.out.join("pretrain_log.jsonl"), p.steps, "pretrain")?;
    let rows = pretrain_tower(
        tower,
        &data.crops,
        &data.labels,
        &popts,
        Some(deadline),
        |r| {
            log.row(r.step, r, || {
                format!(
                    "loss {:.4} (cover {:.4} colour {:.4} acc {:.2} frame {:.4} rest {:.4})",
                    r.loss, r.cover, r.colour, r.colour_acc, r.frame, r.rest
                )
            })
        },
    )?;
    log.finish()?;
    plot_pretrain(&rows, &plan.out)?;
    Ok(rows)
}

/// Every word the simulator's language can produce, so held-out text has no unknowns.
fn base_corpus() -> Vec<String> {
    let mut v: Vec<String> = NamedColor::ALL
        .iter()
        .map(|c| c.name().to_string())
        .collect();
    v.extend(
        [
            "Follow the person man woman first you see",
            "Track the in the shirt and pants wearing a",
            "zero one two three four five many yes no left right",
        ]
        .map(String::from),
    );
    v
}

/// The tokenizer: `--init`'s (so its embeddings line up), else one built
/// from every text the run can see.
fn tokenizer_json(plan: &TrainPlan, g: &Gathered) -> anyhow::Result<String> {
    if let Some(dir) = &plan.start.init {
        return std::fs::read_to_string(dir.join("tokenizer.json"))
            .with_context(|| format!("reading {}/tokenizer.json", dir.display()));
    }
    let corpus: Vec<String> = base_corpus()
        .into_iter()
        .chain(g.data.texts.iter().cloned())
        .chain(g.extra.iter().flat_map(|(e, _)| e.texts.iter().cloned()))
        .collect();
    Ok(vocab::build_tokenizer_json(
        corpus.iter().map(|s| s.as_str()),
    )?)
}

/// Per-channel (x, y, θ) offset and scale mapping the 2nd–98th percentile
/// range of the data to [−1, 1] with 10 % margin. Min/max would let a few
/// extreme plans (backing off, turning round a corner) squeeze the common
/// lateral offsets into a sliver of the range the head can hardly resolve.
fn normalisation(data: &Collected) -> ([f32; 3], [f32; 3]) {
    let mut off = [0f32; 3];
    let mut sc = [1f32; 3];
    for c in 0..3 {
        let mut v: Vec<f32> = data
            .track
            .iter()
            .flat_map(|t| &t.waypoints)
            .map(|w| w[c])
            .filter(|x| x.is_finite())
            .collect();
        if v.len() < 2 {
            continue;
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        let (lo, hi) = (q(0.02), q(0.98));
        if hi > lo {
            off[c] = 0.5 * (lo + hi);
            sc[c] = 0.55 * (hi - lo);
        }
    }
    (off, sc)
}

/// The trained model: the run's vocabulary, the head's normalisation
/// (`--init`'s with `--keep-anchors`, else fitted to the data) and history
/// window, the collector's frozen tower, and `--init`'s weights.
fn build_trainee(plan: &TrainPlan, c: &Collector, g: &Gathered) -> anyhow::Result<Trainee> {
    let tok_json = tokenizer_json(plan, g)?;
    let tok = tokenizers::Tokenizer::from_bytes(tok_json.as_bytes())
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut cfg = plan.model_config.clone();
    cfg.llm.vocab_size = tok.get_vocab_size(true);
    cfg.llm.tie_word_embeddings = true;
    let (off, sc) = match kept_anchors(plan) {
        Some(dir) => {
            let c = TrackVlaConfig::from_file(&dir.join("config.json"))?;
            let h = c
                .action_head
                .context("--init checkpoint has no action head")?;
            (h.traj_offset, h.traj_scale)
        }
        None => normalisation(&g.data),
    };
    let head = cfg
        .action_head
        .as_mut()
        .context("config has no action head")?;
    head.traj_offset = off;
    head.traj_scale = sc;
    if let Some(frames) = plan.history_frames {
        cfg.history_frames = frames;
        tracing::info!(frames, "history window of the trained model");
    }
    let model = load_for_training(cfg.clone(), tok, &gather::load_options(plan))?;
    copy_tower(&c.model, &model)?;
    if let Some(dir) = &plan.start.init {
        let vars = trainable_vars(&model)?;
        let n = crate::train::pretrain::load_vars(&dir.join("model.safetensors"), &vars, false)
            .with_context(|| format!("initialising from {}", dir.display()))?;
        tracing::info!(from = %dir.display(), set = n, of = vars.len(), "initialised from a checkpoint");
    }
    Ok(Trainee {
        model,
        tok_json,
        cfg,
    })
}

/// `--init`'s folder when its anchors and normalisation are kept.
fn kept_anchors(plan: &TrainPlan) -> Option<&std::path::Path> {
    plan.start
        .init
        .as_deref()
        .filter(|_| plan.start.keep_anchors)
}

/// The encoding stage: every frame's tokens from the frozen tower (or the
/// cache), written to `--data-cache`; the extra episodes appended; the
/// recognition questions cut to the trained history window.
fn encode(plan: &TrainPlan, t: &Trainee, g: Gathered) -> anyhow::Result<Encoded> {
    let Gathered {
        mut data,
        mut val,
        cached_banks,
        cache,
        extra,
    } = g;
    let (mut bank, val_bank) = match cached_banks {
        Some(banks) => banks,
        None => {
            let bank = encode_frames(&t.model, &data.crops, 32)?;
            let val_bank = encode_frames(&t.model, &val.crops, 32)?;
            if let Some((dir, key)) = &cache {
                crate::train::aggregate::save(dir, key, (&data, &bank), (&val, &val_bank))?;
                tracing::info!(dir = %dir.display(), "cached the aggregate and its tokens");
            }
            (bank, val_bank)
        }
    };
    // The crops are in the banks now.
    data.crops = Vec::new();
    let aggregate_track = data.track.len();
    if let Some((e, b)) = extra {
        tracing::info!(
            frames = e.labels.len(),
            track = e.track.len(),
            vqa = e.vqa.len(),
            "appended the extra expert episodes"
        );
        data.append(e);
        bank.coarse.extend(b.coarse);
        bank.fine.extend(b.fine);
    }
    if plan.history_frames.is_some() {
        data.window_vqa(t.cfg.history_frames);
        val.window_vqa(t.cfg.history_frames);
    }
    Ok(Encoded {
        data,
        val,
        bank,
        val_bank,
        aggregate_track,
    })
}

/// The head's anchors: `--init`'s with `--keep-anchors`, else K-means++ over
/// the teacher plans.
fn anchors(plan: &TrainPlan, model: &TrackVla, track: &[TrackItem]) -> anyhow::Result<()> {
    if let Some(dir) = kept_anchors(plan) {
        return Ok(load_anchors(model, &dir.join("model.safetensors"))?);
    }
    let k = model
        .config
        .action_head
        .as_ref()
        .context("config has no action head")?
        .num_anchors;
    let flat: Vec<Vec<f32>> = track
        .iter()
        .map(|t| t.waypoints.iter().flatten().copied().collect())
        .collect();
    set_anchors(model, &kmeans::kmeans_pp(&flat, k, 50, plan.seed))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::loader::{LoadOptions, PRESET_TOKENIZER};

    /// `--keep-anchors` reads back exactly the anchors a checkpoint was
    /// saved with, and refuses a count that does not match the config.
    #[test]
    fn load_anchors_round_trip_through_a_checkpoint() {
        let cfg = TrackVlaConfig::preset("tiny").unwrap();
        let model_with = |cfg: TrackVlaConfig| {
            let tok = tokenizers::Tokenizer::from_bytes(PRESET_TOKENIZER).unwrap();
            load_for_training(cfg, tok, &LoadOptions::default()).unwrap()
        };
        let model = model_with(cfg.clone());
        let head = cfg.action_head.as_ref().unwrap();
        let (k, nw) = (head.num_anchors, head.num_waypoints);
        let centres: Vec<Vec<f32>> = (0..k)
            .map(|i| (0..nw * 3).map(|j| (i * 31 + j) as f32 * 0.01).collect())
            .collect();
        set_anchors(&model, &centres).unwrap();
        let dir = tempfile::tempdir().unwrap();
        crate::model::loader::save_checkpoint(
            &model,
            PRESET_TOKENIZER,
            dir.path(),
            candle_core::DType::F32,
        )
        .unwrap();
        let path = dir.path().join("model.safetensors");
        let fresh = model_with(cfg.clone());
        load_anchors(&fresh, &path).unwrap();
        let anchors = |m: &TrackVla| -> Vec<Vec<f32>> {
            let map = m.var_map().unwrap();
            let data = map.data().lock().unwrap();
            let v = data.get("model.action_head.anchors").unwrap();
            v.as_tensor().flatten_from(1).unwrap().to_vec2().unwrap()
        };
        assert_eq!(anchors(&fresh), centres);
        let mut more = cfg;
        more.action_head.as_mut().unwrap().num_anchors = k + 1;
        assert!(load_anchors(&model_with(more), &path).is_err());
    }
}
