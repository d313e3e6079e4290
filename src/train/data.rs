//! Training data from the simulator: expert episodes with DART-style noise
//! injection (the executed plan is the expert's rotated by a slowly varying
//! random angle, so the model also sees off-course states; the label is
//! always the clean teacher plan for the state actually reached) or DAgger
//! episodes a trained checkpoint drives (labelled the same way), every frame
//! through the robot's JPEG path and the frozen vision tower into a
//! [`FrameBank`], plus recognition questions answered from ground truth.

use std::collections::BTreeSet;

use rand::{Rng, SeedableRng};
use rand_distr::Distribution;

use crate::config::VisionConfig;
use crate::error::{Error, Result};
use crate::model::preprocess::{decode_image, resize_center_crop, ImageLimits};
use crate::model::TrackVla;
use crate::sim::dataset::{central, in_view, questions};
use crate::sim::episode::{episode_seed, EpisodeSpec, Sim, SimConfig, Task};
use crate::sim::eval::JPEG_QUALITY;
use crate::sim::expert::Expert;
use crate::sim::metrics::Judge;
use crate::sim::policy::{ModelPolicy, Observation, Policy};
use crate::sim::render::{encode_jpeg, Renderer};
use crate::train::pretrain::{frame_labels, FrameLabels, PersonLabel};
use crate::train::{FrameBank, TrackItem, VqaItem};

/// What to collect.
#[derive(Debug, Clone)]
pub struct CollectOptions {
    pub tasks: Vec<Task>,
    /// Episodes per task.
    pub episodes: usize,
    pub seed: u64,
    /// Step limit per episode.
    pub max_steps: usize,
    /// Largest stationary std (rad) of the heading perturbation; each episode
    /// draws its own level in [0, perturb].
    pub perturb: f32,
    /// A tracking sample every `track_stride` steps.
    pub track_stride: usize,
    /// Recognition questions every `vqa_stride` steps.
    pub vqa_stride: usize,
    /// Frames a recognition question is asked over: the last `vqa_frames`
    /// up to and including the current one, as a session's VQA sees its
    /// history window (1: the current frame alone, as tools/train_tiny.sh's
    /// stages f1–d5 train).
    pub vqa_frames: usize,
    /// Episodes simulated in parallel.
    pub jobs: usize,
    /// Who labels the tracking samples.
    pub teacher: Teacher,
    /// DAgger: a trained checkpoint drives the episodes instead of the
    /// privileged expert (whose blocks of steps it hands over at rate β), so
    /// the samples are the states the student itself reaches, each labelled
    /// by the teacher from there. `None`: the expert drives (with DART noise).
    pub student: Option<Student>,
    /// Episodes to replay instead of driving them, one per episode in
    /// collection order (task by task, episode by episode): each step executes
    /// the recorded plan, so the states (and, with any teacher, their labels)
    /// are those of the recorded run without the student's forward passes.
    /// With `student` set too (its β and block; its model unused), the
    /// student's statistics are scored against this run's labels; without,
    /// they are the recorded run's.
    pub replay: Option<std::sync::Arc<Vec<Drive>>>,
}

/// What one episode executed, step by step: enough to replay it exactly (the
/// simulator is deterministic given its seed and the executed plans), so a
/// DAgger iteration's driven states can be relabelled without re-running the
/// checkpoint that drove them.
#[derive(Debug, Clone, PartialEq)]
pub struct Drive {
    pub task: Task,
    pub seed: u64,
    /// The plan executed at each step (the student's, or the expert's when it
    /// had the block).
    pub plans: Vec<Vec<[f32; 3]>>,
    /// Steps the student drove, and the sum of its last waypoint's distance
    /// (m) from the label's over them (as in [`Collected`]).
    pub student_steps: usize,
    pub student_err_sum: f64,
}

/// The driver of DAgger episodes: a checkpoint fed as `trackvla eval` feeds it.
#[derive(Clone)]
pub struct Student {
    pub model: std::sync::Arc<TrackVla>,
    /// β: the probability that the privileged expert (DART-perturbed) drives
    /// a block instead, so episodes also reach the later parts of a route.
    pub beta: f32,
    /// Steps per block of one driver.
    pub block: usize,
}

impl std::fmt::Debug for Student {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Student")
            .field("beta", &self.beta)
            .field("block", &self.block)
            .finish_non_exhaustive()
    }
}

impl Default for CollectOptions {
    fn default() -> Self {
        Self {
            tasks: vec![Task::Stt, Task::Dt, Task::At],
            episodes: 10,
            seed: 0,
            max_steps: 300,
            perturb: 0.35,
            track_stride: 1,
            vqa_stride: 10,
            vqa_frames: 32,
            jobs: 2,
            teacher: Teacher::Expert,
            student: None,
            replay: None,
        }
    }
}

/// The policy whose plans label the tracking samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, clap::ValueEnum)]
pub enum Teacher {
    /// The privileged expert (true pose and velocity of the target).
    #[default]
    Expert,
    /// [`Expert::camera`]: last sighting, velocity from sightings.
    Camera,
    /// [`Expert::reactive`]: last sighting, no extrapolation.
    Reactive,
    /// [`Expert::anticipating`]: last sighting, dead-reckoned while unseen.
    Anticipating,
}

/// Collected samples and every text they contain (for the vocabulary).
/// Frame ids in the items index `crops` / `labels` (and the [`FrameBank`]
/// later built from them).
#[derive(Default)]
pub struct Collected {
    /// Each frame as the tower sees it: the preprocessor's centre crop.
    pub crops: Vec<image::RgbImage>,
    /// Per frame: cell labels for tower pre-training.
    pub labels: Vec<FrameLabels>,
    pub track: Vec<TrackItem>,
    pub vqa: Vec<VqaItem>,
    pub texts: BTreeSet<String>,
    pub episodes: usize,
    /// DAgger: steps the student drove.
    pub student_steps: usize,
    /// DAgger: sum over those steps of the distance (m) between the student's
    /// last waypoint and the label's.
    pub student_err_sum: f64,
    /// Per episode, in collection order: what it executed (to replay it).
    pub drives: Vec<Drive>,
}

impl Collected {
    /// Appends `p`, renumbering its frame ids after the frames already here
    /// (counted by their labels, which a loaded aggregate keeps without its crops).
    pub fn append(&mut self, p: Collected) {
        let off = self.labels.len();
        self.crops.extend(p.crops);
        self.labels.extend(p.labels);
        self.track.extend(p.track.into_iter().map(|mut t| {
            t.history.iter_mut().for_each(|i| *i += off);
            t.current += off;
            t
        }));
        self.vqa.extend(p.vqa.into_iter().map(|mut v| {
            v.frames.iter_mut().for_each(|i| *i += off);
            v
        }));
        self.texts.extend(p.texts);
        self.episodes += p.episodes;
        self.student_steps += p.student_steps;
        self.student_err_sum += p.student_err_sum;
        self.drives.extend(p.drives);
    }

    /// Keeps only the last `n` frames of every recognition question's window
    /// (a model whose history window is `n` frames asks them over no more, as
    /// a session of it would). Tracking samples keep their whole history: the
    /// window is applied where they are fed. The identity question's two
    /// frames stay whole for `n` ≥ 2.
    pub fn window_vqa(&mut self, n: usize) {
        let n = n.max(1);
        for v in &mut self.vqa {
            let cut = v.frames.len().saturating_sub(n);
            v.frames.drain(..cut);
        }
    }

    /// Counts a step the student drove with `plan`, and its last waypoint's
    /// distance from the label's.
    fn score_student_step(&mut self, plan: &[[f32; 3]], label: &[[f32; 3]]) {
        if let (Some(a), Some(b)) = (plan.last(), label.last()) {
            self.student_err_sum += f64::from((a[0] - b[0]).hypot(a[1] - b[1]));
        }
        self.student_steps += 1;
    }
}

fn sim_err(e: crate::sim::SimError) -> Error {
    Error::Sim(e.to_string())
}

/// Rotates a body-frame plan by `a` radians about the robot.
fn rotate(wps: &[[f32; 3]], a: f32) -> Vec<[f32; 3]> {
    let (s, c) = a.sin_cos();
    wps.iter()
        .map(|w| [c * w[0] - s * w[1], s * w[0] + c * w[1], w[2] + a])
        .collect()
}

/// Encodes every collected frame with `model`'s (frozen) tower into a bank.
pub fn encode_frames(
    model: &TrackVla,
    crops: &[image::RgbImage],
    batch: usize,
) -> Result<FrameBank> {
    let mut bank = FrameBank::default();
    let bar = crate::progress::bar(crops.len(), "encode", "frames");
    for chunk in crops.chunks(batch.max(1)) {
        let refs: Vec<&image::RgbImage> = chunk.iter().collect();
        let px = crate::train::pretrain::crops_to_pixels(&refs, model)?;
        bank.push_encoded(&model.encode_pixels(px)?)?;
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    Ok(bank)
}

/// The (task, seed) of every episode `opts` asks for, task by task: the
/// collection order of [`collect`] and [`tower_frames`].
fn episode_jobs(opts: &CollectOptions) -> Vec<(Task, u64)> {
    opts.tasks
        .iter()
        .enumerate()
        .flat_map(|(ti, &task)| {
            (0..opts.episodes).map(move |i| {
                (
                    task,
                    episode_seed(opts.seed ^ ((ti as u64 + 1) << 40), i as u64),
                )
            })
        })
        .collect()
}

/// Runs the episodes (expert- or student-driven, or replayed from
/// `opts.replay`) on `opts.jobs` threads (merged in a fixed order,
/// so the result does not depend on the thread count); `on_episode` ticks a
/// progress bar. `grid` is the fine-token grid side the frame labels are made for.
pub fn collect(
    vision: &VisionConfig,
    grid: usize,
    opts: &CollectOptions,
    on_episode: impl FnMut(),
) -> Result<Collected> {
    let jobs = episode_jobs(opts);
    if let Some(r) = &opts.replay {
        if r.len() != jobs.len() {
            return Err(Error::Invalid(format!(
                "replay has {} episodes, this collection {}",
                r.len(),
                jobs.len()
            )));
        }
        if let Some(k) = (0..jobs.len()).find(|&k| (r[k].task, r[k].seed) != jobs[k]) {
            return Err(Error::Invalid(format!(
                "replayed episode {k} is not this collection's (another seed or task)"
            )));
        }
    }
    let parts = run_episodes(
        &jobs,
        opts.jobs,
        |k, task, seed| {
            let replay = opts.replay.as_ref().and_then(|r| r.get(k));
            episode(task, seed, vision, grid, opts, replay)
        },
        on_episode,
    )?;
    let mut out = Collected::default();
    for p in parts {
        out.append(p);
    }
    Ok(out)
}

/// Runs `work(k, task, seed)` for every job on `threads` threads and returns
/// the results in job order (so they do not depend on the thread count), the
/// first error in that order if any; `on_episode` ticks as each job ends.
fn run_episodes<T: Send>(
    jobs: &[(Task, u64)],
    threads: usize,
    work: impl Fn(usize, Task, u64) -> Result<T> + Sync,
    mut on_episode: impl FnMut(),
) -> Result<Vec<T>> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut parts: Vec<Option<Result<T>>> = (0..jobs.len()).map(|_| None).collect();
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::channel();
        for _ in 0..threads.clamp(1, jobs.len().max(1)) {
            let tx = tx.clone();
            let (next, work) = (&next, &work);
            scope.spawn(move || loop {
                let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(&(task, seed)) = jobs.get(k) else {
                    break;
                };
                if tx.send((k, work(k, task, seed))).is_err() {
                    break;
                }
            });
        }
        drop(tx);
        for (k, r) in rx {
            on_episode();
            parts[k] = Some(r);
        }
    });
    parts
        .into_iter()
        .map(|p| p.ok_or_else(|| Error::Invalid("a collection worker stopped".into()))?)
        .collect()
}

/// Frames for the tower alone: expert episodes of `opts` (DART-perturbed as in
/// [`collect`]), of which every `stride`-th step is rendered through the
/// robot's JPEG path and labelled, the steps between only simulated. Many
/// more scenes (rooms, light, people) then fit the rendering time that
/// [`collect`] spends on consecutive, nearly identical frames: a tower
/// pre-trained on one collection's few scenes names colours worse on unseen
/// ones (docs/TRAINING.md).
/// Returns the crops and labels, episodes in collection order.
pub fn tower_frames(
    vision: &VisionConfig,
    grid: usize,
    opts: &CollectOptions,
    stride: usize,
    on_episode: impl FnMut(),
) -> Result<(Vec<image::RgbImage>, Vec<FrameLabels>)> {
    let parts = run_episodes(
        &episode_jobs(opts),
        opts.jobs,
        |_, task, seed| tower_episode(task, seed, vision, grid, opts, stride.max(1)),
        on_episode,
    )?;
    let (mut crops, mut labels) = (Vec::new(), Vec::new());
    for (c, l) in parts {
        crops.extend(c);
        labels.extend(l);
    }
    Ok((crops, labels))
}

/// Crops and labels of one episode's rendered steps.
type TowerFrames = (Vec<image::RgbImage>, Vec<FrameLabels>);

/// One expert episode of [`tower_frames`]: every `stride`-th step rendered,
/// starting at an offset drawn from the seed (so short episodes still give
/// frames at varied phases).
fn tower_episode(
    task: Task,
    seed: u64,
    vision: &VisionConfig,
    grid: usize,
    opts: &CollectOptions,
    stride: usize,
) -> Result<TowerFrames> {
    let cfg = SimConfig {
        max_steps: opts.max_steps,
        ..SimConfig::default()
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xDA27);
    let sigma = rng.random::<f32>() * opts.perturb;
    let normal = rand_distr::Normal::new(0.0f32, (sigma * 0.44).max(1e-6))
        .map_err(|e| Error::Invalid(e.to_string()))?;
    let phase = rng.random_range(0..stride);
    let mut sim = Sim::new(EpisodeSpec::generate(task, seed), cfg);
    let mut renderer = Renderer::new(cfg.camera);
    let mut expert = Expert::default();
    let mut judge = Judge::new(cfg.max_steps);
    let (mut crops, mut labels) = (Vec::new(), Vec::new());
    let mut delta = 0f32;
    loop {
        if (sim.step + phase).is_multiple_of(stride) {
            let img = renderer.render(&sim.spec.world, sim.robot, &sim.figures());
            let jpeg = encode_jpeg(&img, JPEG_QUALITY).map_err(sim_err)?;
            let rgb = decode_image(&jpeg, ImageLimits::default())?;
            crops.push(resize_center_crop(&rgb, vision.image_size));
            let people: Vec<PersonLabel> = sim
                .people
                .iter()
                .map(|p| PersonLabel::new(&p.appearance, sim.robot.to_local(p.pos)[0]))
                .collect();
            labels.push(frame_labels(
                renderer.person_ids(),
                cfg.camera.width as usize,
                cfg.camera.height as usize,
                vision,
                grid,
                &people,
            ));
        }
        let wps = expert.act(&sim);
        delta = 0.9 * delta + normal.sample(&mut rng);
        let exec = if sigma > 0.0 {
            rotate(&wps, delta)
        } else {
            wps
        };
        if judge.push(sim.apply(&exec)).is_some() {
            break;
        }
    }
    Ok((crops, labels))
}

/// One episode of `task`, driven by the expert or the student, or replaying
/// `replay` (frame ids local to it).
fn episode(
    task: Task,
    seed: u64,
    vision: &VisionConfig,
    grid: usize,
    opts: &CollectOptions,
    replay: Option<&Drive>,
) -> Result<Collected> {
    let mut out = Collected::default();
    let cfg = SimConfig {
        max_steps: opts.max_steps,
        ..SimConfig::default()
    };
    let spec = EpisodeSpec::generate(task, seed);
    let instruction = spec.instruction.clone();
    out.texts.insert(instruction.clone());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xDA27);
    let sigma = rng.random::<f32>() * opts.perturb;
    let normal = rand_distr::Normal::new(0.0f32, (sigma * 0.44).max(1e-6))
        .map_err(|e| Error::Invalid(e.to_string()))?;
    let mut sim = Sim::new(spec, cfg);
    let mut renderer = Renderer::new(cfg.camera);
    let mut expert = Expert::default();
    let mut teacher = match opts.teacher {
        Teacher::Expert => None,
        Teacher::Camera => Some(Expert::camera()),
        Teacher::Reactive => Some(Expert::reactive()),
        Teacher::Anticipating => Some(Expert::anticipating()),
    };
    let mut driver = match &opts.student {
        Some(s) if replay.is_none() => {
            let mut p = ModelPolicy::new(s.model.clone());
            p.reset(&instruction, seed).map_err(sim_err)?;
            Some(p)
        }
        _ => None,
    };
    let mut executed: Vec<Vec<[f32; 3]>> = Vec::new();
    // Its own generator, so β = 1 replays the expert episode exactly.
    let mut block_rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xB10C);
    let mut expert_drives = true;
    let mut judge = Judge::new(cfg.max_steps);
    let mut labels = Vec::new();
    let mut centres: Vec<Option<usize>> = Vec::new();
    let mut vqa_here: Vec<(usize, Vec<usize>, String, String)> = Vec::new();
    let mut delta = 0f32;
    loop {
        let step = sim.step;
        let img = renderer.render(&sim.spec.world, sim.robot, &sim.figures());
        let jpeg = encode_jpeg(&img, JPEG_QUALITY).map_err(sim_err)?;
        let rgb = decode_image(&jpeg, ImageLimits::default())?;
        out.crops.push(resize_center_crop(&rgb, vision.image_size));
        let people: Vec<PersonLabel> = sim
            .people
            .iter()
            .map(|p| PersonLabel::new(&p.appearance, sim.robot.to_local(p.pos)[0]))
            .collect();
        out.labels.push(frame_labels(
            renderer.person_ids(),
            cfg.camera.width as usize,
            cfg.camera.height as usize,
            vision,
            grid,
            &people,
        ));
        let wps = expert.act(&sim);
        let label = match teacher.as_mut() {
            Some(t) => t.act(&sim),
            None => wps.clone(),
        };
        // Who drives this block. A replay draws the same blocks as the drive
        // it repeats, so its driven steps are known and scored against this
        // run's labels.
        if let Some(s) = &opts.student {
            if step.is_multiple_of(s.block.max(1)) {
                expert_drives = block_rng.random::<f32>() < s.beta;
            }
        }
        // The student sees every frame (its history window), drives or not.
        let student = match driver.as_mut() {
            Some(p) => {
                let obs = Observation {
                    step,
                    jpeg: Some(&jpeg),
                    sim: &sim,
                };
                Some(p.act(&obs).map_err(sim_err)?)
            }
            None => None,
        };
        let view = in_view(&sim);
        centres.push(central(&view, cfg.camera.width as f32));
        if step.is_multiple_of(opts.vqa_stride.max(1)) {
            for (q, a) in questions(&sim, &view, &mut rng) {
                let first = step + 1 - opts.vqa_frames.clamp(1, step + 1);
                vqa_here.push((step, (first..=step).collect(), q, a));
            }
            // Identity over time: the central person now vs 2 s ago.
            if step >= 20 {
                if let (Some(now), Some(then)) = (centres[step], centres[step - 20]) {
                    let a = if now == then { "yes" } else { "no" };
                    vqa_here.push((
                        step,
                        vec![step - 20, step],
                        "Is the person in the centre of the last frame the same person as in the centre of the first frame?".into(),
                        a.into(),
                    ));
                }
            }
        }
        delta = 0.9 * delta + normal.sample(&mut rng);
        let exec = match (replay, student) {
            (Some(d), _) => {
                let plan = d.plans.get(step).cloned().ok_or_else(|| {
                    Error::Invalid(format!(
                        "replayed episode (seed {seed}) ended at step {} but runs on here",
                        d.plans.len()
                    ))
                })?;
                if !expert_drives {
                    out.score_student_step(&plan, &label);
                }
                plan
            }
            (None, student) => match student {
                Some(own) if !expert_drives => {
                    out.score_student_step(&own, &label);
                    own
                }
                _ if sigma > 0.0 => rotate(&wps, delta),
                _ => wps,
            },
        };
        labels.push(label);
        let obs = sim.apply(&exec);
        executed.push(exec);
        if judge.push(obs).is_some() {
            break;
        }
    }
    if let Some(d) = replay {
        if d.plans.len() != executed.len() {
            return Err(Error::Invalid(format!(
                "replayed episode (seed {seed}) recorded {} steps but ended after {} \
                 (the simulator changed since it was recorded?)",
                d.plans.len(),
                executed.len()
            )));
        }
        if opts.student.is_none() {
            // No blocks to draw: the recorded run's figures (its teacher's).
            out.student_steps = d.student_steps;
            out.student_err_sum = d.student_err_sum;
        } else if out.student_steps != d.student_steps {
            return Err(Error::Invalid(format!(
                "replayed episode (seed {seed}): {} driven steps recorded, {} with this β and block",
                d.student_steps, out.student_steps
            )));
        }
    }
    out.drives.push(Drive {
        task,
        seed,
        plans: executed,
        student_steps: out.student_steps,
        student_err_sum: out.student_err_sum,
    });
    let ids: Vec<usize> = (0..out.crops.len()).collect();
    for (t, wps) in labels.into_iter().enumerate() {
        if t.is_multiple_of(opts.track_stride.max(1)) {
            out.track.push(TrackItem {
                history: ids[..t].to_vec(),
                current: ids[t],
                instruction: instruction.clone(),
                waypoints: wps,
            });
        }
    }
    for (_, frames, q, a) in vqa_here {
        out.texts.insert(q.clone());
        out.texts.insert(a.clone());
        out.vqa.push(VqaItem {
            frames: frames.into_iter().map(|f| ids[f]).collect(),
            question: q,
            answer: a,
        });
    }
    out.episodes = 1;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tower's frames are the expert episodes' own states, every
    /// `stride`-th step from one phase, with the same labels: without noise
    /// injection both collections drive the same episode, so the strided
    /// crops are a regular subsequence of the full ones.
    #[test]
    fn tower_frames_are_every_stride_th_frame_of_the_expert_episode() {
        let cfg = crate::config::TrackVlaConfig::preset("tiny").expect("tiny preset");
        let grid = cfg.pooling.fine_grid;
        let opts = CollectOptions {
            tasks: vec![Task::Stt, Task::Dt],
            episodes: 1,
            max_steps: 40,
            perturb: 0.0,
            ..Default::default()
        };
        let full = collect(&cfg.vision, grid, &opts, || {}).unwrap();
        // Frames of the first (STT) episode: its drive's step count.
        let n0 = full.drives[0].plans.len();
        for stride in [1usize, 4] {
            let (crops, labels) = tower_frames(&cfg.vision, grid, &opts, stride, || {}).unwrap();
            assert_eq!(crops.len(), labels.len());
            let first = (0..stride)
                .find(|&j| full.crops[j] == crops[0])
                .expect("the first tower frame is one of the episode's first frames");
            let per_ep0 = (n0 - first).div_ceil(stride);
            assert!(crops.len() > per_ep0, "the second episode gave no frames");
            for i in 0..per_ep0 {
                let j = first + i * stride;
                assert!(
                    crops[i] == full.crops[j],
                    "stride {stride}: frame {i} is not step {j}"
                );
                assert_eq!(labels[i].cover, full.labels[j].cover);
                assert_eq!(labels[i].global, full.labels[j].global);
            }
            if stride == 1 {
                assert_eq!(crops.len(), full.crops.len());
            }
        }
    }

    /// Recognition questions are asked over the history window ending at
    /// their frame (as a session's VQA sees it); the identity question over
    /// the frame 2 s earlier and the current one.
    #[test]
    fn vqa_items_see_the_window_ending_at_their_frame() {
        let cfg = crate::config::TrackVlaConfig::preset("tiny").expect("tiny preset");
        let opts = CollectOptions {
            tasks: vec![Task::Stt],
            episodes: 1,
            max_steps: 45,
            vqa_frames: 8,
            ..Default::default()
        };
        let data = collect(&cfg.vision, cfg.pooling.fine_grid, &opts, || {}).unwrap();
        let mut windows = 0;
        for v in &data.vqa {
            let last = *v.frames.last().unwrap();
            if v.question.starts_with("Is the person in the centre") {
                assert_eq!(v.frames, vec![last - 20, last], "{v:?}");
                continue;
            }
            assert_eq!(last % opts.vqa_stride, 0, "{v:?}");
            let want: Vec<usize> = (last + 1 - (last + 1).min(8)..=last).collect();
            assert_eq!(v.frames, want, "{v:?}");
            windows += usize::from(v.frames.len() == 8);
        }
        assert!(windows > 0, "no question saw a full window");
        // A 3-frame history window keeps each question's last 3 frames.
        let before = data.vqa.clone();
        let mut data = data;
        data.window_vqa(3);
        assert_eq!(data.vqa.len(), before.len());
        for (s, v) in data.vqa.iter().zip(&before) {
            let want = &v.frames[v.frames.len().saturating_sub(3)..];
            assert_eq!(s.frames, want, "{v:?}");
            assert_eq!((&s.question, &s.answer), (&v.question, &v.answer));
        }
        assert!(data.vqa.iter().any(|s| s.frames.len() == 3));
        assert!(
            data.vqa.iter().any(|s| s.frames.len() == 2),
            "identity question cut"
        );
    }

    /// DAgger: with β = 0 the student drives every step and the samples are
    /// the states it reached (not the expert's); with β = 1 the expert
    /// drives every block and the episode is the expert-only one, sample for
    /// sample; a second student run repeats the first.
    #[test]
    fn dagger_episodes_are_driven_by_the_student_at_rate_one_minus_beta() {
        let cfg = crate::config::TrackVlaConfig::preset("tiny").expect("tiny preset");
        let model = std::sync::Arc::new(
            crate::model::loader::load_model("tiny", &Default::default()).expect("random tiny"),
        );
        let base = CollectOptions {
            tasks: vec![Task::Stt],
            episodes: 1,
            max_steps: 30,
            teacher: Teacher::Reactive,
            ..Default::default()
        };
        let run = |beta: Option<f32>| {
            let opts = CollectOptions {
                student: beta.map(|beta| Student {
                    model: model.clone(),
                    beta,
                    block: 10,
                }),
                ..base.clone()
            };
            collect(&cfg.vision, cfg.pooling.fine_grid, &opts, || {}).unwrap()
        };
        let expert = run(None);
        let replay = run(Some(1.0));
        let student = run(Some(0.0));
        assert_eq!(expert.student_steps, 0);
        assert_eq!(replay.student_steps, 0);
        let wps = |c: &Collected| -> Vec<Vec<[f32; 3]>> {
            c.track.iter().map(|t| t.waypoints.clone()).collect()
        };
        assert_eq!(wps(&replay), wps(&expert));
        assert_eq!(replay.crops, expert.crops);
        assert_eq!(student.student_steps, student.track.len());
        assert!(student.student_err_sum > 0.0);
        assert_ne!(
            student.crops, expert.crops,
            "the student's states are the expert's"
        );
        // Labels still come from the teacher: the first frame is the same
        // state, so its label is the expert episode's.
        assert_eq!(student.track[0].waypoints, expert.track[0].waypoints);
    }

    /// A student-driven collection replayed from its drives, without the
    /// student, gives the same samples and statistics; relabelled by another
    /// teacher, the same states; a drive cut short or for another episode is
    /// an error, not silently other data.
    #[test]
    fn replayed_drives_repeat_the_student_episodes_without_the_student() {
        let cfg = crate::config::TrackVlaConfig::preset("tiny").expect("tiny preset");
        let model = std::sync::Arc::new(
            crate::model::loader::load_model("tiny", &Default::default()).expect("random tiny"),
        );
        let base = CollectOptions {
            tasks: vec![Task::Stt, Task::Dt],
            episodes: 1,
            max_steps: 40,
            teacher: Teacher::Reactive,
            ..Default::default()
        };
        let collect_with =
            |opts: &CollectOptions| collect(&cfg.vision, cfg.pooling.fine_grid, opts, || {});
        let driven = collect_with(&CollectOptions {
            student: Some(Student {
                model,
                beta: 0.5,
                block: 10,
            }),
            ..base.clone()
        })
        .unwrap();
        assert!(driven.student_steps > 0 && driven.student_steps < driven.track.len());
        assert_eq!(driven.drives.len(), 2);
        // Another model, so a replay that ran it would reach other states.
        let other = std::sync::Arc::new(
            crate::model::loader::load_model(
                "tiny",
                &crate::model::loader::LoadOptions {
                    seed: 99,
                    ..Default::default()
                },
            )
            .expect("random tiny"),
        );
        let replay_with = |teacher, drives: Vec<Drive>, student: Option<Student>| {
            collect_with(&CollectOptions {
                teacher,
                replay: Some(std::sync::Arc::new(drives)),
                student,
                ..base.clone()
            })
        };
        let replay = |teacher, drives| replay_with(teacher, drives, None);
        let again = replay(Teacher::Reactive, driven.drives.clone()).unwrap();
        assert_eq!(again.crops, driven.crops);
        let wps = |c: &Collected| -> Vec<Vec<[f32; 3]>> {
            c.track.iter().map(|t| t.waypoints.clone()).collect()
        };
        assert_eq!(wps(&again), wps(&driven));
        let qa = |c: &Collected| -> Vec<(Vec<usize>, String, String)> {
            c.vqa
                .iter()
                .map(|v| (v.frames.clone(), v.question.clone(), v.answer.clone()))
                .collect()
        };
        assert_eq!(qa(&again), qa(&driven));
        assert_eq!(again.student_steps, driven.student_steps);
        assert_eq!(again.student_err_sum, driven.student_err_sum);
        assert_eq!(again.drives, driven.drives);
        let blocks = |beta| Student {
            model: other.clone(),
            beta,
            block: 10,
        };
        let scored =
            replay_with(Teacher::Reactive, driven.drives.clone(), Some(blocks(0.5))).unwrap();
        assert_eq!(scored.crops, driven.crops);
        assert_eq!(scored.student_steps, driven.student_steps);
        assert_eq!(scored.student_err_sum, driven.student_err_sum);
        // Relabelled: the same states, driven steps scored against the new labels.
        let relabelled =
            replay_with(Teacher::Expert, driven.drives.clone(), Some(blocks(0.5))).unwrap();
        assert_eq!(relabelled.crops, driven.crops);
        assert_eq!(relabelled.student_steps, driven.student_steps);
        assert_ne!(relabelled.student_err_sum, driven.student_err_sum);
        assert!(
            replay_with(Teacher::Reactive, driven.drives.clone(), Some(blocks(0.2))).is_err(),
            "another β draws other blocks"
        );
        let mut short = driven.drives.clone();
        short[0].plans.pop();
        assert!(replay(Teacher::Reactive, short).is_err());
        let mut swapped = driven.drives.clone();
        swapped.swap(0, 1);
        assert!(replay(Teacher::Reactive, swapped).is_err());
    }
}
