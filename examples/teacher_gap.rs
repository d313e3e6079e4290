//! Where the student's plans part from its teacher's, measured on the states the
//! student reaches itself (docs/TRAINING.md).
//!
//! `compare MODEL TASK EPISODES SEED [never|in|out]`: drives episodes with the checkpoint and, at
//! every step, asks the anticipating teacher for its plan; prints the last
//! waypoint's gap (chosen plan, and the nearest of the 40 denoised anchors), with
//! the target in view and not, and the score rank of that nearest anchor.
//! An optional last argument `in` / `out` lets the teacher drive the steps where
//! the target is in / out of view (the student's plans still scored): how much of
//! the gap to the teacher's success rate each kind of state holds. Two more,
//! `TAU PRIOR_EPISODES`, drive with the logit-adjusted choice (score − τ·ln π,
//! π each anchor's mean probability over PRIOR_EPISODES other episodes).
//! `collect MODEL OUT TASK EPISODES SEED`: the same drive, storing the LLM's last
//! hidden state and the teacher's plan per step (DAgger's labels).
//! `fit MODEL OUT_DIR STEPS LR DATA...`: trains the action head alone on those
//! pairs (SPEC §1's head loss, λ = 100; episodes with (index + file) % 5 == 0
//! held out) and reports the held-out chosen-plan error: is the head
//! under-trained for the conditions its LLM gives?
//! `probe DATA...`: held-out R² of a ridge read-out from those conditions to the
//! teacher's last waypoint (x, y, θ).
//!
//! `cargo run --release --example teacher_gap -- compare /tmp/runs/k2 stt 8 2000`

use std::collections::HashMap;
use std::path::Path;

use anyhow::Context;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::{Rng, SeedableRng};
use trackvla::config::TrackVlaConfig;
use trackvla::model::loader::{load_dir, load_for_training, save_checkpoint, LoadOptions};
use trackvla::model::preprocess::{decode_image, ImageLimits};
use trackvla::model::{Noise, TrackOutput, TrackVla};
use trackvla::sim::episode::{episode_seed, EpisodeSpec, Sim, SimConfig, Task};
use trackvla::sim::eval::JPEG_QUALITY;
use trackvla::sim::expert::Expert;
use trackvla::sim::metrics::Judge;
use trackvla::sim::render::{encode_jpeg, Renderer};
use trackvla::train::{head_loss, lr_at, pretrain, vars_where, TrainOptions};

fn load(dir: &Path) -> anyhow::Result<TrackVla> {
    let opts = LoadOptions {
        dtype: DType::F32,
        device: Device::Cpu,
        seed: 0,
        quantize: None,
        ..Default::default()
    };
    let cfg = TrackVlaConfig::from_file(&dir.join("config.json"))?;
    let tok = tokenizers::Tokenizer::from_file(dir.join("tokenizer.json"))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let model = load_for_training(cfg, tok, &opts)?;
    let vars = vars_where(&model, |_| true)?;
    let n = pretrain::load_vars(&dir.join("model.safetensors"), &vars, true)?;
    eprintln!("loaded {n} of {} tensors", vars.len());
    Ok(model)
}

/// One step of a drive: the simulator before the step, the student's output,
/// the teacher's plan.
struct Visit<'a> {
    sim: &'a Sim,
    out: &'a TrackOutput,
    /// The plan the student drives: its best-scored anchor's, or the
    /// prior-adjusted choice's.
    chosen: &'a [[f32; 3]],
    teacher: &'a [[f32; 3]],
}

/// Who drives a step: the student, or the teacher when the target is in view
/// (`In`), out of view (`Out`).
#[derive(Clone, Copy, PartialEq, Debug)]
enum Swap {
    Never,
    In,
    Out,
}

/// Episodes' success rate and mean tracking rate.
struct Score {
    success: usize,
    tr: f64,
}

/// Drives `episodes` of `task` with the model (the teacher in the states `swap`
/// names); `visit` sees every step.
fn drive(
    model: &TrackVla,
    (task, episodes, seed): (Task, usize, u64),
    swap: Swap,
    adjust: Option<&[f32]>,
    mut visit: impl FnMut(usize, &Visit) -> anyhow::Result<()>,
) -> anyhow::Result<Score> {
    let cfg = SimConfig::default();
    let mut score = Score {
        success: 0,
        tr: 0.0,
    };
    for i in 0..episodes {
        let spec = EpisodeSpec::generate(task, episode_seed(seed, i as u64));
        let instruction = spec.instruction.clone();
        let noise = Noise::Seed(spec.seed);
        let mut sim = Sim::new(spec, cfg);
        let mut renderer = Renderer::new(cfg.camera);
        let mut teacher = Expert::anticipating();
        teacher.reset();
        let mut judge = Judge::new(cfg.max_steps);
        let mut history = Vec::new();
        loop {
            let img = renderer.render(&sim.spec.world, sim.robot, &sim.figures());
            let jpeg = encode_jpeg(&img, JPEG_QUALITY)?;
            let rgb = decode_image(&jpeg, ImageLimits::default())?;
            let enc = model.encode_images(&[rgb])?;
            let current = enc.frames()?.into_iter().next().context("no frame")?;
            let out = model.track(&history, &current, &instruction, &noise)?;
            history.push(current);
            if history.len() > model.config.history_frames {
                history.remove(0);
            }
            let t = teacher.act(&sim);
            let chosen = match adjust {
                None => out.best.clone(),
                Some(adj) => adjusted_choice(&out, adj)?,
            };
            visit(
                i,
                &Visit {
                    sim: &sim,
                    out: &out,
                    chosen: &chosen,
                    teacher: &t,
                },
            )?;
            let teacher_drives = match swap {
                Swap::Never => false,
                Swap::In => sim.faces(0),
                Swap::Out => !sim.faces(0),
            };
            let plan = if teacher_drives { &t } else { &chosen };
            if judge.push(sim.apply(plan)).is_some() {
                break;
            }
        }
        let m = judge.finish();
        score.success += usize::from(m.success);
        score.tr += f64::from(m.tr) / episodes as f64;
        eprintln!("episode {i}: {} steps, success {}", m.steps, m.success);
    }
    Ok(score)
}

/// The denoised anchor with the highest score less its adjustment (τ · ln π,
/// π the classifier's mean probability per anchor): logit adjustment, which
/// trades the label prior's pull towards frequent anchors for balanced error.
fn adjusted_choice(out: &TrackOutput, adj: &[f32]) -> anyhow::Result<Vec<[f32; 3]>> {
    let scores = out.scores.to_vec1::<f32>()?;
    let j = scores
        .iter()
        .zip(adj)
        .map(|(s, a)| s - a)
        .enumerate()
        .fold(
            (0, f32::NEG_INFINITY),
            |b, (j, x)| if x > b.1 { (j, x) } else { b },
        )
        .0;
    let traj = out.trajectories.get(j)?.to_vec2::<f32>()?;
    Ok(traj.iter().map(|w| [w[0], w[1], w[2]]).collect())
}

/// Per-anchor adjustment τ · ln(mean sigmoid score) over `episodes` episodes of
/// `task` from `seed`, driven by the model's own best plans.
fn anchor_prior(
    model: &TrackVla,
    (task, episodes, seed): (Task, usize, u64),
    tau: f32,
) -> anyhow::Result<Vec<f32>> {
    let mut sum: Vec<f64> = Vec::new();
    let mut n = 0f64;
    drive(model, (task, episodes, seed), Swap::Never, None, |_, v| {
        let scores = v.out.scores.to_vec1::<f32>()?;
        sum.resize(scores.len(), 0.0);
        for (s, z) in sum.iter_mut().zip(&scores) {
            *s += 1.0 / (1.0 + (-f64::from(*z)).exp());
        }
        n += 1.0;
        Ok(())
    })?;
    let prior: Vec<f64> = sum.iter().map(|s| s / n.max(1.0)).collect();
    eprintln!("anchor prior (mean sigmoid, {n} steps): {prior:.3?}");
    Ok(prior
        .iter()
        .map(|p| tau * (p.max(1e-6).ln() as f32))
        .collect())
}

fn task_arg(s: &str) -> anyhow::Result<Task> {
    Ok(serde_json::from_str(&format!("\"{s}\""))?)
}

/// Distance between two waypoints' positions.
fn gap(a: &[f32], b: &[f32; 3]) -> f64 {
    (((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)) as f64).sqrt()
}

fn compare(a: &[String]) -> anyhow::Result<()> {
    // The served path: weights as tensors, not variables (whose ops are the training path's).
    let opts = LoadOptions {
        dtype: DType::F32,
        device: Device::Cpu,
        seed: 0,
        quantize: None,
        ..Default::default()
    };
    let model = load_dir(Path::new(&a[2]), &opts)?;
    let (task, episodes, seed) = (task_arg(&a[3])?, a[4].parse()?, a[5].parse()?);
    let swap = match a.get(6).map(|s| s.as_str()) {
        None | Some("never") => Swap::Never,
        Some("in") => Swap::In,
        Some("out") => Swap::Out,
        Some(o) => anyhow::bail!("unknown swap {o} (never, in, out)"),
    };
    // Optional logit adjustment: `TAU PRIOR_EPISODES` after the swap; the prior
    // is estimated on other seeds (seed + 10,000) of the same task.
    let adjust = match (a.get(7), a.get(8)) {
        (Some(tau), Some(pe)) => Some(anchor_prior(
            &model,
            (task, pe.parse()?, seed + 10_000),
            tau.parse()?,
        )?),
        _ => None,
    };
    // Per group (target in view, not): steps, chosen gap, nearest-anchor gap.
    let mut g = [[0f64; 3]; 2];
    // Mean last waypoint (x, y, θ): student, teacher.
    let mut mean = [[0f64; 3]; 2];
    let mut rank = [0usize; 6];
    // By robot–target distance (< 2, 2–3, 3–4, ≥ 4 m): steps, student's and teacher's last x.
    let mut by_dist = [[0f64; 3]; 4];
    let score = drive(
        &model,
        (task, episodes, seed),
        swap,
        adjust.as_deref(),
        |_, v| {
            let last = v.teacher.len() - 1;
            let t = &v.teacher[last];
            let s = &v.chosen[last];
            let trajs = v.out.trajectories.to_vec3::<f32>()?;
            let scores = v.out.scores.to_vec1::<f32>()?;
            let gaps: Vec<f64> = trajs.iter().map(|tr| gap(&tr[last], t)).collect();
            let (near, near_gap) = gaps.iter().enumerate().fold(
                (0, f64::INFINITY),
                |b, (j, &e)| if e < b.1 { (j, e) } else { b },
            );
            rank[scores.iter().filter(|&&x| x > scores[near]).count().min(5)] += 1;
            let k = usize::from(!v.sim.faces(0));
            g[k][0] += 1.0;
            g[k][1] += gap(s, t);
            g[k][2] += near_gap;
            let tp = v.sim.target().pos;
            let d = (v.sim.robot.x - tp[0]).hypot(v.sim.robot.y - tp[1]);
            let bin = &mut by_dist[(d.max(1.0) as usize - 1).min(3)];
            bin[0] += 1.0;
            bin[1] += f64::from(s[0]);
            bin[2] += f64::from(t[0]);
            for c in 0..3 {
                mean[0][c] += s[c] as f64;
                mean[1][c] += t[c] as f64;
            }
            Ok(())
        },
    )?;
    let n = g[0][0] + g[1][0];
    let all = |c: usize| (g[0][c] + g[1][c]) / n;
    println!(
        "{task:?}, teacher drives {swap:?}: {episodes} episodes, SR {} %, TR {:.3}, {n} steps",
        100 * score.success / episodes.max(1),
        score.tr
    );
    println!(
        "last waypoint mean (x, y, θ): student ({:.3}, {:.3}, {:.3}), teacher ({:.3}, {:.3}, {:.3})",
        mean[0][0] / n, mean[0][1] / n, mean[0][2] / n, mean[1][0] / n, mean[1][1] / n, mean[1][2] / n
    );
    println!(
        "gap to the teacher's last waypoint: chosen {:.3} m, nearest anchor {:.3} m",
        all(1),
        all(2)
    );
    for (k, name) in ["target in view", "target not in view"].iter().enumerate() {
        let m = g[k][0].max(1.0);
        println!(
            "  {name}: {} steps, chosen {:.3} m, nearest anchor {:.3} m",
            g[k][0],
            g[k][1] / m,
            g[k][2] / m
        );
    }
    for (b, name) in ["< 2 m", "2-3 m", "3-4 m", ">= 4 m"].iter().enumerate() {
        let m = by_dist[b][0].max(1.0);
        println!(
            "  target {name} away: {} steps, last waypoint x student {:.3}, teacher {:.3}",
            by_dist[b][0],
            by_dist[b][1] / m,
            by_dist[b][2] / m
        );
    }
    println!("score rank of the nearest anchor (0, 1, 2, 3, 4, 5+): {rank:?}");
    Ok(())
}

fn collect(a: &[String]) -> anyhow::Result<()> {
    let model = load(Path::new(&a[2]))?;
    let out = &a[3];
    let (task, episodes, seed) = (task_arg(&a[4])?, a[5].parse()?, a[6].parse()?);
    let (mut conds, mut plans, mut eps, mut facing) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let score = drive(&model, (task, episodes, seed), Swap::Never, None, |i, v| {
        conds.extend(v.out.last_hidden.to_vec1::<f32>()?);
        plans.extend(v.teacher.iter().flatten().copied());
        eps.push(i as u32);
        facing.push(u32::from(v.sim.faces(0)));
        Ok(())
    })?;
    let n = eps.len();
    let d = conds.len() / n.max(1);
    let nw = plans.len() / (3 * n.max(1));
    let mut map = HashMap::new();
    map.insert(
        "cond".to_string(),
        Tensor::from_vec(conds, (n, d), &Device::Cpu)?,
    );
    map.insert(
        "plan".to_string(),
        Tensor::from_vec(plans, (n, nw, 3), &Device::Cpu)?,
    );
    map.insert(
        "episode".to_string(),
        Tensor::from_vec(eps, n, &Device::Cpu)?,
    );
    map.insert(
        "facing".to_string(),
        Tensor::from_vec(facing, n, &Device::Cpu)?,
    );
    candle_core::safetensors::save(&map, out)?;
    eprintln!("{n} samples, SR {}/{episodes}", score.success);
    Ok(())
}

/// Collected states of one side of the split.
#[derive(Default)]
struct Data {
    conds: Vec<Vec<f32>>,
    plans: Vec<Vec<[f32; 3]>>,
    facing: Vec<bool>,
}

/// The collected files' states, split by episode: (index + file) % 5 == 0 held out.
fn load_split(files: &[String]) -> anyhow::Result<(Data, Data)> {
    let (mut train, mut held) = (Data::default(), Data::default());
    for (k, file) in files.iter().enumerate() {
        let m = candle_core::safetensors::load(file, &Device::Cpu)?;
        let get = |name: &str| m.get(name).with_context(|| format!("{file}: no {name}"));
        let cond = get("cond")?.to_vec2::<f32>()?;
        let plan = get("plan")?.to_vec3::<f32>()?;
        let ep = get("episode")?.to_vec1::<u32>()?;
        let fa = get("facing")?.to_vec1::<u32>()?;
        for (i, c) in cond.into_iter().enumerate() {
            let d = if (ep[i] as usize + k).is_multiple_of(5) {
                &mut held
            } else {
                &mut train
            };
            d.conds.push(c);
            d.plans
                .push(plan[i].iter().map(|w| [w[0], w[1], w[2]]).collect());
            d.facing.push(fa[i] == 1);
        }
    }
    eprintln!("train {} held-out {}", train.plans.len(), held.plans.len());
    Ok((train, held))
}

fn cond_tensor(d: &Data) -> anyhow::Result<Tensor> {
    let dim = d.conds.first().map_or(0, |c| c.len());
    let flat: Vec<f32> = d.conds.iter().flatten().copied().collect();
    Ok(Tensor::from_vec(flat, (d.conds.len(), dim), &Device::Cpu)?)
}

/// Mean gap between the chosen plan's and the teacher's last waypoint: all,
/// target in view, not in view.
fn chosen_err(model: &TrackVla, data: &Data, conds: &Tensor) -> anyhow::Result<(f64, f64, f64)> {
    let head = model.action_head().context("no head")?;
    let n = data.plans.len();
    let (mut all, mut f, mut nf, mut cf) = (0.0, 0.0, 0.0, 0usize);
    for s in (0..n).step_by(256) {
        let b = (n - s).min(256);
        let cond = conds.narrow(0, s, b)?;
        let cfg = head.config();
        let noise = Tensor::zeros(
            (b, cfg.num_anchors, cfg.num_waypoints, 3),
            DType::F32,
            &Device::Cpu,
        )?;
        let out = head.sample(&cond, &noise)?;
        let trajs = out.trajectories.to_dtype(DType::F32)?;
        for j in 0..b {
            let best = trajs.get(j)?.get(out.best[j])?.to_vec2::<f32>()?;
            let p = &data.plans[s + j];
            let last = p.len() - 1;
            let e = gap(&best[last], &p[last]);
            all += e;
            if data.facing[s + j] {
                f += e;
                cf += 1;
            } else {
                nf += e;
            }
        }
    }
    Ok((
        all / n as f64,
        f / cf.max(1) as f64,
        nf / (n - cf).max(1) as f64,
    ))
}

fn fit(a: &[String]) -> anyhow::Result<()> {
    let dir = Path::new(&a[2]);
    let model = load(dir)?;
    let out = Path::new(&a[3]);
    let steps: usize = a[4].parse()?;
    let lr: f64 = a[5].parse()?;
    let (train, val) = load_split(&a[6..])?;
    let (train_c, val_c) = (cond_tensor(&train)?, cond_tensor(&val)?);
    let report = |step: usize, model: &TrackVla| -> anyhow::Result<()> {
        let (v, vf, vn) = chosen_err(model, &val, &val_c)?;
        let (t, _, _) = chosen_err(model, &train, &train_c)?;
        println!(
            "step {step}: held-out chosen err {v:.3} (facing {vf:.3}, not {vn:.3}) | train {t:.3}"
        );
        Ok(())
    };
    report(0, &model)?;
    let vars: Vec<Var> = vars_where(&model, |k| {
        k.contains("action_head.") && !k.ends_with("action_head.anchors")
    })?
    .into_iter()
    .map(|(_, v)| v)
    .collect();
    let opts = TrainOptions {
        steps,
        batch_track: 64,
        lr,
        warmup_steps: steps / 20,
        ..Default::default()
    };
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr,
            weight_decay: 0.01,
            ..Default::default()
        },
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let head = model.action_head().context("no head")?;
    let n = train.plans.len();
    let mut acc = (0.0, 0.0);
    let t0 = std::time::Instant::now();
    for step in 0..steps {
        opt.set_learning_rate(lr_at(&opts, step));
        let idx: Vec<u32> = (0..64).map(|_| rng.random_range(0..n) as u32).collect();
        let cond = train_c.index_select(&Tensor::new(idx.as_slice(), &Device::Cpu)?, 0)?;
        let wps: Vec<&[[f32; 3]]> = idx
            .iter()
            .map(|&i| train.plans[i as usize].as_slice())
            .collect();
        let (mse, bce) = head_loss(head, &cond, &wps, &opts, &mut rng)?;
        let total = (&mse + (&bce * opts.lambda)?)?;
        opt.backward_step(&total)?;
        acc.0 += mse.to_scalar::<f32>()? as f64;
        acc.1 += bce.to_scalar::<f32>()? as f64;
        if (step + 1) % 250 == 0 {
            println!(
                "  steps {}: mse {:.4} bce {:.4} ({:.1} s)",
                step + 1,
                acc.0 / 250.0,
                acc.1 / 250.0,
                t0.elapsed().as_secs_f64()
            );
            acc = (0.0, 0.0);
        }
        if (step + 1) % 1000 == 0 || step + 1 == steps {
            report(step + 1, &model)?;
        }
    }
    let tok = std::fs::read(dir.join("tokenizer.json"))?;
    save_checkpoint(&model, &tok, out, DType::F32)?;
    std::fs::copy(dir.join("config.json"), out.join("config.json"))?;
    Ok(())
}

/// Held-out R² of a ridge read-out from the collected conditions to the
/// teacher's last waypoint (x, y, θ): how much of the plan the condition carries
/// linearly, on unseen episodes (same split as `fit`).
fn probe(a: &[String]) -> anyhow::Result<()> {
    let (train, held) = load_split(&a[2..])?;
    let rows = |d: &Data| -> (Vec<Vec<f64>>, Vec<[f64; 3]>) {
        let x = d
            .conds
            .iter()
            .map(|c| c.iter().map(|&v| f64::from(v)).collect())
            .collect();
        let y = d
            .plans
            .iter()
            .map(|p| p.last().map_or([0.0; 3], |w| w.map(f64::from)))
            .collect();
        (x, y)
    };
    let ((mut xt, yt), (mut xv, yv)) = (rows(&train), rows(&held));
    // Standardise on the fitting set, then append the intercept.
    let d = xt.first().map_or(0, |r| r.len());
    let n = xt.len().max(1) as f64;
    for j in 0..d {
        let mean = xt.iter().map(|r| r[j]).sum::<f64>() / n;
        let sd = (xt.iter().map(|r| (r[j] - mean).powi(2)).sum::<f64>() / n)
            .sqrt()
            .max(1e-9);
        for r in xt.iter_mut().chain(xv.iter_mut()) {
            r[j] = (r[j] - mean) / sd;
        }
    }
    for r in xt.iter_mut().chain(xv.iter_mut()) {
        r.push(1.0);
    }
    for penalty in [1e-3, 1e-2, 1e-1] {
        let mut line = format!("penalty {penalty}:");
        for (c, name) in ["x", "y", "θ"].iter().enumerate() {
            let ytc: Vec<f64> = yt.iter().map(|y| y[c]).collect();
            let yvc: Vec<f64> = yv.iter().map(|y| y[c]).collect();
            let held = pretrain::ridge_r2((&xt, &ytc), (&xv, &yvc), penalty)?;
            let fit = pretrain::ridge_r2((&xt, &ytc), (&xt, &ytc), penalty)?;
            line += &format!(" {name} R² {held:.3} (in-sample {fit:.3})");
        }
        println!("{line}");
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    match a.get(1).map(|s| s.as_str()) {
        Some("compare") => compare(&a),
        Some("collect") => collect(&a),
        Some("fit") => fit(&a),
        Some("probe") => probe(&a),
        _ => anyhow::bail!("usage: teacher_gap compare|collect|fit|probe ..."),
    }
}
