//! The training loop learns: on a synthetic task where the colour of the
//! frame decides both the trajectory and the answer, a few hundred steps
//! take the loss down, pick the right anchor, and answer correctly.

mod common;

use common::fixtures;
use rand::SeedableRng;
use trackvla::config::TrackVlaConfig;
use trackvla::model::loader::{load_model, load_random_with_tokenizer, LoadOptions};
use trackvla::model::Noise;
use trackvla::train::{self, vocab, FrameBank, TrackItem, TrainOptions, VqaItem};

/// A plan at `speed` (1: 0.2 m per waypoint) bending to the left (`turn` > 0)
/// or right; the last waypoint of a unit-speed plan is (2.0, 0.8·turn).
fn plan(speed: f32, turn: f32) -> Vec<[f32; 3]> {
    (0..10)
        .map(|k| {
            let s = 0.2 * speed * (k + 1) as f32;
            [s, turn * s * s * 0.2, turn * s * 0.2]
        })
        .collect()
}

fn trajectory(turn: f32) -> Vec<[f32; 3]> {
    plan(1.0, turn)
}

/// The fixture's tiny model, a word tokenizer, and a synthetic task: the
/// colour of the frame decides the trajectory and the answer.
struct Setup {
    model: trackvla::model::TrackVla,
    tok_json: String,
    bank: FrameBank,
    track: Vec<TrackItem>,
    vqa: Vec<VqaItem>,
}

const COLOURS: [(&str, [u8; 3], f32); 2] = [
    ("red", [220u8, 30, 30], 1.0f32),
    ("blue", [30, 30, 220], -1.0f32),
];

/// 40 anchors: the two plans the task asks for, exactly, and 38 plans at other
/// speeds (0.5 and 1.45), at least 0.49 m (mean waypoint distance) from either.
/// The nearest anchor to each label is then exact and the choice between the
/// colours' plans well separated; [`learned`] states the margins its checks keep.
fn anchors() -> Vec<Vec<f32>> {
    let flat = |p: Vec<[f32; 3]>| p.into_iter().flatten().collect::<Vec<f32>>();
    let mut out: Vec<Vec<f32>> = COLOURS.iter().map(|c| flat(trajectory(c.2))).collect();
    for speed in [0.5f32, 1.45] {
        for j in 0..19 {
            out.push(flat(plan(speed, -1.5 + 3.0 * j as f32 / 18.0)));
        }
    }
    out
}

/// A fault injected into the synthetic task, to show the learning test can fail.
#[derive(Clone, Copy)]
enum Labels {
    /// Each colour's own plan and answer.
    True,
    /// Plans and answers drawn independently of the colour (a fixed
    /// permutation that gives each colour half of each label).
    Shuffled,
}

fn setup() -> Setup {
    setup_with(Labels::True)
}

fn setup_with(labels: Labels) -> Setup {
    let mut cfg = TrackVlaConfig::from_file(&fixtures().join("ckpt-f32/config.json")).unwrap();
    cfg.llm.tie_word_embeddings = true;
    let corpus = [
        "Follow the person",
        "What color is the wall?",
        "red",
        "blue",
    ];
    let tok_json = vocab::build_tokenizer_json(corpus).unwrap();
    let tok = tokenizers::Tokenizer::from_bytes(tok_json.as_bytes()).unwrap();
    cfg.llm.vocab_size = tok.get_vocab_size(true);
    let model = load_random_with_tokenizer(
        cfg,
        tok,
        &LoadOptions {
            seed: 5,
            ..Default::default()
        },
    )
    .unwrap();

    let mut bank = FrameBank::default();
    let mut track = Vec::new();
    let mut vqa = Vec::new();
    for (i, (_, rgb, _)) in COLOURS.iter().enumerate() {
        let mut imgs = Vec::new();
        for k in 0..4u8 {
            let c = image::Rgb([rgb[0].saturating_sub(k * 5), rgb[1], rgb[2] + k]);
            imgs.push(image::RgbImage::from_pixel(32, 24, c));
        }
        let ids = bank.add(&model, &imgs).unwrap();
        // Which colour's labels sample j of this colour gets.
        let label = |j: usize| match labels {
            Labels::True => i,
            Labels::Shuffled => (i + j) % 2,
        };
        for j in 1..ids.len() {
            track.push(TrackItem {
                history: ids[..j].to_vec(),
                current: ids[j],
                instruction: "Follow the person".into(),
                waypoints: trajectory(COLOURS[label(j)].2),
            });
        }
        for j in 0..2 {
            vqa.push(VqaItem {
                frames: ids.clone(),
                question: "What color is the wall?".into(),
                answer: COLOURS[label(j)].0.to_string(),
            });
        }
    }
    train::set_anchors(&model, &anchors()).unwrap();
    Setup {
        model,
        tok_json,
        bank,
        track,
        vqa,
    }
}

/// `stop_after` replays the start of a longer run exactly (same schedule,
/// same samples), which is how a run stopped by its time budget is reproduced.
#[test]
fn stop_after_replays_the_start_of_a_longer_run() {
    let opts = TrainOptions {
        steps: 12,
        batch_track: 2,
        batch_vqa: 1,
        warmup_steps: 3,
        ..Default::default()
    };
    let a = setup();
    let full = train::train(&a.model, &a.bank, &a.track, &a.vqa, &opts, None, |_| {}).unwrap();
    let b = setup();
    let short = TrainOptions {
        stop_after: Some(5),
        ..opts.clone()
    };
    let part = train::train(&b.model, &b.bank, &b.track, &b.vqa, &short, None, |_| {}).unwrap();
    assert_eq!((full.len(), part.len()), (12, 5));
    for (f, p) in full.iter().zip(&part) {
        assert_eq!((f.step, f.lr, f.loss), (p.step, p.lr, p.loss));
    }
    // The schedule is the 12-step one: no decay to the end at step 5.
    assert!(part[4].lr > 0.5 * opts.lr, "{:?}", part[4]);
}

/// The sampling seed of the learning tests (batch draws, diffusion noise):
/// `default`, or `TRACKVLA_TEST_SAMPLE_SEED`, so that a reader can see that a
/// verdict does not hang on it.
fn sample_seed(default: u64) -> u64 {
    std::env::var("TRACKVLA_TEST_SAMPLE_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

/// The optimiser settings of the colour task.
fn colour_task_options() -> TrainOptions {
    let seed = sample_seed(0);
    TrainOptions {
        // The plateau before the head reads the colour from the condition ends
        // between steps 450 and 600 (sampling seed 0, logged every 50 steps):
        // 1,200 leaves room.
        steps: 1200,
        batch_track: 8,
        batch_vqa: 2,
        lr: 3e-3,
        warmup_steps: 10,
        lambda: 1.0,
        // The recipe's plan read-out: a direct gradient for the condition.
        plan_probe: 100.0,
        seed,
        ..Default::default()
    }
}

/// What a model that learned the colour task does, checked with the offline
/// checks `trackvla train` reports; `Err` says which check failed. Each bound
/// sits far from what training reaches. Over sampling seeds 0–7: the loss
/// falls to at most 0.0035 of its start (bound 0.1); every turn is to the
/// colour's side (bound 0.99; shuffled labels: at most 0.5); the last
/// waypoint is at most 0.49 of the constant plan's error away (bound 1;
/// shuffled labels: at least 1.13); every answer is right. The exact anchor
/// is not checked: which of the 40 the classifier picks after the second
/// denoising pass varies from seed to seed while the plan it gives does not.
fn learned(s: &Setup, log: &[train::LogRow]) -> Result<(), String> {
    let first: f32 = log[..10].iter().map(|r| r.loss).sum::<f32>() / 10.0;
    let last: f32 = log[log.len() - 10..].iter().map(|r| r.loss).sum::<f32>() / 10.0;
    eprintln!("loss {first:.3} → {last:.3}");
    let v = train::validate(&s.model, &s.bank, &s.track, 4).map_err(|e| e.to_string())?;
    let acc = train::vqa_accuracy(&s.model, &s.bank, &s.vqa).map_err(|e| e.to_string())?;
    eprintln!("{v:?}\n{acc:?}");
    if last >= 0.1 * first {
        return Err(format!("loss {first} → {last}"));
    }
    if v.side_acc < 0.99 || v.final_err_m > v.const_final_err_m {
        return Err(format!("{v:?}"));
    }
    if acc.accuracy < 0.99 {
        return Err(format!("{acc:?}"));
    }
    Ok(())
}

#[test]
fn training_learns_a_colour_conditioned_policy_and_answer() {
    let s = setup();
    // λ = 1, as the simulator recipe trains (SPEC §1.11's λ = 100 swamps the
    // regression of this tiny model).
    let opts = colour_task_options();
    let log = train::train(&s.model, &s.bank, &s.track, &s.vqa, &opts, None, |r| {
        if r.step % 50 == 0 {
            eprintln!("{r:?}")
        }
    })
    .unwrap();
    learned(&s, &log).unwrap();

    // Round trip through a checkpoint folder, then check behaviour with the inference path.
    let dir = tempfile::tempdir().unwrap();
    trackvla::model::loader::save_checkpoint(
        &s.model,
        s.tok_json.as_bytes(),
        dir.path(),
        candle_core::DType::F32,
    )
    .unwrap();
    let m = load_model(dir.path().to_str().unwrap(), &LoadOptions::default()).unwrap();
    for (name, rgb, turn) in COLOURS {
        let imgs: Vec<_> = (0..3)
            .map(|_| image::RgbImage::from_pixel(32, 24, image::Rgb(rgb)))
            .collect();
        let f = m.encode_images(&imgs).unwrap().frames().unwrap();
        let out = m
            .track(&f[..2], &f[2], "Follow the person", &Noise::Zero)
            .unwrap();
        // The label's last y is 0.8·turn: the plan must bend to the colour's side.
        let last_y = out.best[9][1];
        eprintln!(
            "{name}: last waypoint y {last_y:.3} (label {:.3})",
            0.8 * turn
        );
        assert!(
            last_y * turn > 0.2,
            "{name}: final y {last_y}, the label's is {}",
            0.8 * turn
        );
        let ans = m.vqa(&f, "What color is the wall?").unwrap();
        assert_eq!(ans.answer, name, "{name}: answered {:?}", ans.answer);
    }
}

/// The same training on labels that do not depend on the colour fails the
/// same checks: they measure what was learned from the frames, not what any
/// run of the optimiser reaches.
#[test]
fn training_on_shuffled_labels_fails_the_learning_checks() {
    let s = setup_with(Labels::Shuffled);
    let opts = colour_task_options();
    let log = train::train(&s.model, &s.bank, &s.track, &s.vqa, &opts, None, |_| {}).unwrap();
    // Validated against the true labels.
    let truth = setup();
    let check = Setup {
        model: s.model,
        tok_json: s.tok_json,
        bank: s.bank,
        track: truth.track,
        vqa: truth.vqa,
    };
    let verdict = learned(&check, &log);
    assert!(
        verdict.is_err(),
        "learned from shuffled labels: {verdict:?}"
    );
}

/// A tower-sized model (seeded) and synthetic frames for it: a coloured
/// block in a random cell, its colour as the "shirt".
fn tower_setup() -> (
    trackvla::model::TrackVla,
    Vec<image::RgbImage>,
    Vec<trackvla::train::pretrain::FrameLabels>,
) {
    use trackvla::sim::people::NamedColor;
    use trackvla::train::pretrain::{frame_labels, PersonLabel};
    let mut cfg = TrackVlaConfig::from_file(&fixtures().join("ckpt-f32/config.json")).unwrap();
    // Wide enough for the target token's label channels.
    cfg.vision.hidden_size = trackvla::train::pretrain::TARGET_DIMS.div_ceil(8) * 8;
    let model = load_random_with_tokenizer(
        cfg.clone(),
        tokenizers::Tokenizer::from_bytes(
            vocab::build_tokenizer_json(["Follow the person"])
                .unwrap()
                .as_bytes(),
        )
        .unwrap(),
        &LoadOptions {
            seed: 9,
            ..Default::default()
        },
    )
    .unwrap();
    let s = cfg.vision.image_size;
    let cell = s / 8;
    let palette = [
        (0usize, NamedColor::ALL[0]),
        (1, NamedColor::ALL[1]),
        (2, NamedColor::ALL[2]),
    ];
    let mut crops = Vec::new();
    let mut labels = Vec::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for k in 0..24 {
        use rand::Rng;
        let (ci, colour) = palette[k % 3];
        let (r, c) = (rng.random_range(0..7usize), rng.random_range(0..7usize));
        let rgb = colour.rgb().map(|v| (v * 255.0) as u8);
        let mut img = image::RgbImage::from_pixel(s as u32, s as u32, image::Rgb([90, 90, 90]));
        let mut ids = vec![0u8; s * s];
        for y in r * cell..(r + 2) * cell {
            for x in c * cell..(c + 1) * cell {
                img.put_pixel(x as u32, y as u32, image::Rgb(rgb));
                ids[y * s + x] = 1;
            }
        }
        let p = PersonLabel {
            shirt: ci as u8,
            pants: ((ci + 1) % 3) as u8,
            man: ci == 0,
            depth: 1.0 + ci as f32,
        };
        labels.push(frame_labels(&ids, s, s, &cfg.vision, 8, &[p]));
        crops.push(img);
    }
    (model, crops, labels)
}

/// Vision pre-training learns the per-cell labels (a coloured block in a
/// random cell, its colour as the "shirt"), and every tower variable moves.
#[test]
fn tower_pretraining_learns_cell_colours() {
    use trackvla::train::pretrain::{pretrain_tower, tower_vars, PretrainOptions};
    let (model, crops, labels) = tower_setup();
    let before: Vec<_> = tower_vars(&model)
        .unwrap()
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().copy().unwrap()))
        .collect();
    let opts = PretrainOptions {
        steps: 150,
        batch: 8,
        lr: 3e-3,
        seed: sample_seed(1),
        ..Default::default()
    };
    let log = pretrain_tower(&model, &crops, &labels, &opts, None, |_| {}).unwrap();
    let mean = |rows: &[trackvla::train::pretrain::PretrainRow],
                f: fn(&trackvla::train::pretrain::PretrainRow) -> f32| {
        rows.iter().map(f).sum::<f32>() / rows.len() as f32
    };
    let (first, last) = (&log[..10], &log[log.len() - 20..]);
    eprintln!(
        "tower: loss {:.4} → {:.4}, colour accuracy {:.3}",
        mean(first, |r| r.loss),
        mean(last, |r| r.loss),
        mean(last, |r| r.colour_acc)
    );
    assert!(
        mean(last, |r| r.loss) < 0.3 * mean(first, |r| r.loss),
        "loss {} → {}",
        mean(first, |r| r.loss),
        mean(last, |r| r.loss)
    );
    assert!(
        mean(last, |r| r.colour_acc) > 0.9,
        "colour accuracy {}",
        mean(last, |r| r.colour_acc)
    );
    for ((name, old), (_, new)) in before.iter().zip(tower_vars(&model).unwrap()) {
        let d = (old - new.as_tensor())
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap();
        assert!(d.to_scalar::<f32>().unwrap() > 0.0, "{name} did not move");
    }
}

/// Pre-training with the brightness augmentation is seeded: a run stopped
/// after a few steps (`stop_after`) repeats the start of the longer run step
/// for step, and the augmentation changes what is trained on.
#[test]
fn tower_pretraining_stop_after_replays_the_longer_run() {
    use trackvla::train::pretrain::{pretrain_tower, PretrainOptions};
    let run = |gain_jitter: f32, stop_after: Option<usize>| {
        let (model, crops, labels) = tower_setup();
        let opts = PretrainOptions {
            steps: 12,
            batch: 4,
            lr: 3e-3,
            seed: 5,
            gain_jitter,
            stop_after,
            ..Default::default()
        };
        pretrain_tower(&model, &crops, &labels, &opts, None, |_| {})
            .unwrap()
            .iter()
            .map(|r| r.loss)
            .collect::<Vec<f32>>()
    };
    let short = run(0.3, Some(4));
    let long = run(0.3, None);
    assert_eq!(short.len(), 4);
    assert_eq!(long.len(), 12);
    assert_eq!(short[..], long[..4]);
    let plain = run(0.0, Some(4));
    assert_ne!(plain, short, "the brightness gain changed nothing");
}

/// `depth_weight` weighs the ln-depth channels' squared error in the loss
/// pre-training minimises: on one frame, the first step's loss at weight w
/// exceeds the loss at 1 by 4 (w − 1) × those channels' share of the label
/// mean, computed here from the tower's own tokens and the cell targets.
#[test]
fn tower_pretraining_weighs_the_depth_channels_in_its_loss() {
    use trackvla::train::pretrain::{
        cell_targets, crops_to_pixels, label_channel_weights, pretrain_tower, PretrainOptions,
        PERSON_WEIGHT, TARGET_DIMS, T_GLOBAL,
    };
    let first_loss = |depth_weight: f32| {
        let (model, crops, labels) = tower_setup();
        let opts = PretrainOptions {
            steps: 1,
            batch: 2,
            lr: 1e-3,
            seed: 4,
            depth_weight,
            ..Default::default()
        };
        let log = pretrain_tower(&model, &crops[..1], &labels[..1], &opts, None, |_| {}).unwrap();
        log[0].loss as f64
    };
    // The depth channels' squared error on the one frame, person cells
    // weighed in the local channels as the loss weighs them.
    let (model, crops, labels) = tower_setup();
    let px = crops_to_pixels(&[&crops[0]], &model).unwrap();
    let fine = model.encode_pixels(px).unwrap().fine.squeeze(0).unwrap();
    let fine = fine.to_vec2::<f32>().unwrap();
    let c = fine[0].len();
    let tgt = cell_targets(&labels[0], c);
    let w = 5f32;
    let extra = label_channel_weights(w);
    let mut depth_sq = 0f64;
    for (j, row) in fine.iter().enumerate() {
        let person = if labels[0].cover[j] > 0.0 {
            1.0 + PERSON_WEIGHT
        } else {
            1.0
        };
        for k in 0..TARGET_DIMS {
            if extra[k] != 1.0 {
                let e = (row[k] - tgt[j * c + k]) as f64;
                let pw = if k < T_GLOBAL { person } else { 1.0 } as f64;
                depth_sq += pw * e * e;
            }
        }
    }
    let want = 4.0 * (w as f64 - 1.0) * depth_sq / (fine.len() * TARGET_DIMS) as f64;
    let got = first_loss(w) - first_loss(1.0);
    assert!(want > 1e-4, "the depth channels' error is {want}");
    assert!(
        (got - want).abs() < 1e-3 * want.max(1e-3) + 1e-5,
        "loss rose by {got}, want {want}"
    );
}

/// Soft anchor labels (`--soft-anchors τ`): each anchor's share is
/// ∝ exp(−(d_k − d_min)/τ) of its mean waypoint distance from the plan,
/// computed here by hand for three anchors along the x axis.
#[test]
fn soft_anchor_labels_share_credit_by_distance() {
    let anchors = vec![
        vec![[1.2f32, 0.0, 0.0]; 2],
        vec![[1.0, 0.0, 0.0]; 2],
        vec![[0.5, 0.0, 0.0]; 2],
    ];
    let plan = [[1.0f32, 0.0, 0.0]; 2];
    let y = train::soft_anchor_labels(&anchors, &plan, 0.1);
    // Distances 0.2, 0, 0.5 m → weights e^-2, 1, e^-5.
    let w = [(-2.0f64).exp(), 1.0, (-5.0f64).exp()];
    let z: f64 = w.iter().sum();
    for (k, (got, want)) in y.iter().zip(w.iter().map(|x| x / z)).enumerate() {
        assert!(
            (f64::from(*got) - want).abs() < 1e-6,
            "anchor {k}: {got} vs {want}"
        );
    }
    assert_eq!(train::nearest_anchor(&anchors, &plan), 1);
    let sharp = train::soft_anchor_labels(&anchors, &plan, 1e-4);
    assert!(sharp[1] > 0.999_999 && sharp[0] < 1e-6, "{sharp:?}");
}

/// The head loss uses the soft labels when asked (same draws, same MSE, another
/// BCE) and reduces to SPEC's one-hot BCE as τ → 0.
#[test]
fn head_loss_takes_soft_anchor_labels() {
    let s = setup();
    let head = s.model.action_head().expect("a head");
    let d = s.model.config.llm.hidden_size;
    let cond = candle_core::Tensor::randn(0f32, 1.0, (3, d), &candle_core::Device::Cpu).unwrap();
    let plans = [trajectory(1.0), trajectory(-1.0), trajectory(0.3)];
    let wps: Vec<&[[f32; 3]]> = plans.iter().map(|p| p.as_slice()).collect();
    let loss = |temp: f64| {
        let opts = TrainOptions {
            soft_anchor_temp: temp,
            ..Default::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (mse, bce) = train::head_loss(head, &cond, &wps, &opts, &mut rng).unwrap();
        (
            mse.to_scalar::<f32>().unwrap(),
            bce.to_scalar::<f32>().unwrap(),
        )
    };
    let (mse0, bce0) = loss(0.0);
    let (mse1, bce1) = loss(0.1);
    let (mse2, bce2) = loss(1e-6);
    assert_eq!(mse0, mse1, "the soft labels changed the draws");
    assert_eq!(mse0, mse2);
    assert!(
        (bce0 - bce1).abs() > 1e-3,
        "soft labels ignored: BCE {bce0} vs {bce1}"
    );
    assert!(
        (bce0 - bce2).abs() < 1e-4 * bce0.abs().max(1.0),
        "τ → 0 is not one-hot: {bce0} vs {bce2}"
    );
}
