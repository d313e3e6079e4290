//! The TrackVLA model: frames → trajectory (tracking) or answer (VQA).
//!
//! One readable forward: preprocess → EVA vision tower → grid pooling →
//! projector → prompt with visual tokens → LLaMA → last hidden state →
//! anchor-based diffusion head → best trajectory (paper §3, SPEC §1).

pub mod action_head;
pub mod diffusion;
pub mod fingerprint;
pub mod fused;
pub mod linear;
pub mod llama;
pub mod loader;
pub mod ops;
pub mod packed;
pub mod pooling;
pub mod preprocess;
pub mod projector;
pub mod prompt;
pub mod tokenizer;
pub mod vision;

pub use fingerprint::fingerprint;

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use image::RgbImage;
use rand::SeedableRng;
use rand_distr::Distribution;

use crate::config::TrackVlaConfig;
use crate::error::{Error, Result};
use action_head::ActionHead;
use llama::Llama;
use pooling::GridPooling;
use preprocess::Preprocessor;
use projector::Projector;
use prompt::{Piece, Prompt, PromptBuilder, Visual};
use vision::VisionTower;

/// How the anchors are perturbed before denoising.
#[derive(Debug, Clone)]
pub enum Noise {
    /// ε = 0: the output depends on the frames and instruction only.
    Zero,
    /// ε ~ N(0, I) from a ChaCha8 generator with this seed.
    Seed(u64),
    /// A given ε `(M, Nw, 3)`.
    Given(Tensor),
}

/// One frame after the vision tower and pooling, in vision-feature space.
/// Sessions keep these so each frame passes through the tower once.
#[derive(Debug, Clone)]
pub struct FrameTokens {
    /// `(coarse², C)`
    pub coarse: Tensor,
    /// `(fine², C)`
    pub fine: Tensor,
}

/// What a frame contributes as context before the current frame (tracking
/// history) or as a VQA frame: its coarse tokens. Implemented by
/// [`FrameTokens`] (just encoded) and [`HistoryFrame`] (kept by a session),
/// so the model reads either without converting.
pub trait HistoryTokens {
    /// `(coarse², C)`
    fn coarse(&self) -> &Tensor;
}

impl HistoryTokens for FrameTokens {
    fn coarse(&self) -> &Tensor {
        &self.coarse
    }
}

/// A frame kept in a session's history window: its coarse tokens only, in
/// storage of its own (see [`HistoryFrame::new`]). A history frame's fine
/// tokens are never read again (tracking and VQA see history frames coarse)
/// and are 16× the coarse ones at the 7B grids, so they are not kept.
#[derive(Debug, Clone)]
pub struct HistoryFrame {
    coarse: Tensor,
}

impl HistoryFrame {
    /// Copies `coarse` `(coarse², C)` into storage of its own. A frame's
    /// tokens come out of the vision tower as a view into the whole batch's
    /// tensor; keeping that view would pin the batch (up to `max_batch`
    /// frames) for as long as the frame stays in a history window.
    /// `Tensor::copy` would not do: it clones the whole underlying storage,
    /// and `contiguous` returns the view itself when it is already
    /// contiguous. The copy is also detached from any autograd graph.
    pub fn new(coarse: &Tensor) -> Result<Self> {
        Ok(Self {
            coarse: coarse.force_contiguous()?.detach(),
        })
    }

    /// The history frame of freshly encoded `tokens` (their fine tokens are
    /// dropped: history frames are read coarse only).
    pub fn from_tokens(tokens: &FrameTokens) -> Result<Self> {
        Self::new(&tokens.coarse)
    }

    /// `(coarse², C)`
    pub fn coarse(&self) -> &Tensor {
        &self.coarse
    }
}

impl HistoryTokens for HistoryFrame {
    fn coarse(&self) -> &Tensor {
        HistoryFrame::coarse(self)
    }
}

impl<T: HistoryTokens + ?Sized> HistoryTokens for &T {
    fn coarse(&self) -> &Tensor {
        (**self).coarse()
    }
}

/// Everything computed for a batch of frames, for dumps and parity checks.
#[derive(Debug, Clone)]
pub struct EncodedFrames {
    /// `(F, 3, S, S)`
    pub pixel_values: Tensor,
    /// `(F, N, C)`
    pub patch_features: Tensor,
    /// `(F, coarse², C)`
    pub coarse: Tensor,
    /// `(F, fine², C)`
    pub fine: Tensor,
}

impl EncodedFrames {
    /// Per-frame tokens, oldest first.
    pub fn frames(&self) -> Result<Vec<FrameTokens>> {
        (0..self.coarse.dim(0)?)
            .map(|i| {
                Ok(FrameTokens {
                    coarse: self.coarse.get(i)?,
                    fine: self.fine.get(i)?,
                })
            })
            .collect()
    }
}

/// Wall time of each stage of one request, in milliseconds.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct StageTimes {
    pub llm_ms: f64,
    pub action_ms: f64,
}

/// One tracking step's inputs, for [`TrackVla::track_batch`]. The history
/// is any [`HistoryTokens`]: just-encoded [`FrameTokens`] (the default) or a
/// session's [`HistoryFrame`]s.
#[derive(Debug, Clone)]
pub struct TrackRequest<'a, H = FrameTokens> {
    /// Frames before the current one, oldest first (windowed to `history_frames`).
    pub history: &'a [H],
    pub current: &'a FrameTokens,
    pub instruction: &'a str,
    pub noise: Noise,
}

/// The result of one tracking step.
#[derive(Debug, Clone)]
pub struct TrackOutput {
    /// `(Nw, 3)` body-frame waypoints of the best anchor.
    pub best: Vec<[f32; 3]>,
    pub best_index: usize,
    pub best_score: f32,
    pub prompt_ids: Vec<i64>,
    /// `(L, D)`
    pub input_embeds: Tensor,
    /// `(D)`
    pub last_hidden: Tensor,
    /// `(M, Nw, 3)` the noise used.
    pub noise: Tensor,
    /// `(M, Nw, 3)`
    pub trajectories: Tensor,
    /// `(M)`
    pub scores: Tensor,
    pub times: StageTimes,
}

/// The result of one VQA request.
#[derive(Debug, Clone)]
pub struct VqaOutput {
    pub answer: String,
    /// Generated ids, EOS included if produced.
    pub answer_ids: Vec<u32>,
    pub prompt_ids: Vec<i64>,
    /// `(L, D)`
    pub input_embeds: Tensor,
    pub times: StageTimes,
}

/// The whole model, loaded once and shared read-only.
pub struct TrackVla {
    pub config: TrackVlaConfig,
    preprocessor: Preprocessor,
    vision: VisionTower,
    pooling: GridPooling,
    projector: Projector,
    llm: Llama,
    action_head: Option<ActionHead>,
    prompts: PromptBuilder,
    device: Device,
    dtype: DType,
    /// The CPU kernel the linear layers are packed for (bf16 weights over
    /// `dtype` = f32 activations), if they are.
    cpu_kernel: Option<packed::Kernel>,
    /// Synchronise the device at stage boundaries so that stage times are
    /// device times ([`TrackVla::set_synced_timing`]).
    synced_timing: bool,
    /// The trainable variables when the weights are random / being trained.
    vars: Option<candle_nn::VarMap>,
}

use crate::elapsed_ms as ms;

impl TrackVla {
    /// Builds every stage from `weights`, whose names follow SPEC §2.
    pub fn from_weights(
        config: TrackVlaConfig,
        weights: &crate::weights::Weights,
        tokenizer: tokenizers::Tokenizer,
    ) -> Result<Self> {
        Self::from_parts(config, weights, tokenizer, None)
    }

    /// As [`TrackVla::from_weights`], with the LLM given (e.g. from a GGUF file) instead of read from `weights`.
    pub fn from_parts(
        config: TrackVlaConfig,
        weights: &crate::weights::Weights,
        tokenizer: tokenizers::Tokenizer,
        llm: Option<Llama>,
    ) -> Result<Self> {
        let vb = weights.root();
        let m = vb.pp("model");
        let vision = VisionTower::load(m.pp("vision_tower"), &config.vision)?;
        let projector = Projector::load(
            m.pp("mm_projector"),
            config.vision.hidden_size,
            config.llm.hidden_size,
        )?;
        let llm = match llm {
            Some(l) => l,
            None => Llama::load(vb.clone(), &config.llm)?,
        };
        let action_head = match &config.action_head {
            Some(a) => Some(ActionHead::load(
                m.pp("action_head"),
                a,
                config.llm.hidden_size,
            )?),
            None => None,
        };
        let vocab = tokenizer.get_vocab_size(true);
        if vocab > config.llm.vocab_size {
            return Err(Error::Config {
                origin: "tokenizer".into(),
                message: format!(
                    "tokenizer has {vocab} tokens but llm.vocab_size is {}",
                    config.llm.vocab_size
                ),
            });
        }
        let prompts = PromptBuilder::new(
            tokenizer,
            config.llm.bos_token_id,
            config.coarse_tokens(),
            config.fine_tokens(),
        );
        Ok(Self {
            preprocessor: Preprocessor::new(&config.vision),
            pooling: GridPooling::new(&config.vision, &config.pooling),
            vision,
            projector,
            llm,
            action_head,
            prompts,
            device: weights.device().clone(),
            dtype: weights.dtype(),
            cpu_kernel: weights.packing(),
            synced_timing: false,
            vars: weights.var_map().cloned(),
            config,
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }
    /// The dtype of activations and of every tensor but packed weights.
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    /// The CPU kernel the linear layers are packed for, if they are.
    pub fn cpu_kernel(&self) -> Option<packed::Kernel> {
        self.cpu_kernel
    }
    /// The dtype as `--dtype` names it: `bf16` for packed bf16 linear layers
    /// (over f32 activations), else [`TrackVla::dtype`].
    pub fn dtype_name(&self) -> &'static str {
        if self.cpu_kernel.is_some() {
            "bf16"
        } else {
            self.dtype.as_str()
        }
    }
    /// Makes stage times true device times: with `on`, every stage boundary
    /// ([`TrackVla::stage_boundary`]) waits for the device's queued work. On a
    /// GPU kernels run asynchronously, so without it a stage's time is the
    /// time to queue its kernels and the next stage that reads a result pays
    /// for them (vision work is counted as LLM time). Costs a little
    /// throughput on a GPU (the host stops queueing ahead), nothing on the CPU;
    /// off by default, on for `trackvla track`, `profile` and `serve
    /// --synced-timing`.
    pub fn set_synced_timing(&mut self, on: bool) {
        self.synced_timing = on;
    }

    /// Whether stage boundaries synchronise the device.
    pub fn synced_timing(&self) -> bool {
        self.synced_timing
    }

    /// The end of a timed stage: waits for the device when synced timing is
    /// on (see [`TrackVla::set_synced_timing`]), else returns at once.
    pub fn stage_boundary(&self) -> Result<()> {
        if self.synced_timing {
            crate::device::synchronize(&self.device)?;
        }
        Ok(())
    }

    pub fn can_track(&self) -> bool {
        self.action_head.is_some()
    }
    pub fn tokenizer(&self) -> &tokenizers::Tokenizer {
        self.prompts.tokenizer()
    }
    /// The model's variables when built from random weights (for training).
    pub fn var_map(&self) -> Option<&candle_nn::VarMap> {
        self.vars.as_ref()
    }
    /// Quantizes the LLM's linear layers (see [`Llama::quantize`]).
    pub fn quantize_llm(&mut self, kind: candle_core::quantized::GgmlDType) -> Result<usize> {
        self.llm.quantize(kind)
    }

    /// The action head, absent for VQA-only checkpoints.
    pub fn action_head(&self) -> Option<&ActionHead> {
        self.action_head.as_ref()
    }
    pub fn prompts(&self) -> &PromptBuilder {
        &self.prompts
    }
    pub fn llm(&self) -> &Llama {
        &self.llm
    }

    /// Decoded RGB frames → pixel values `(F, 3, S, S)` on the model's
    /// device. The frames are normalised and stacked in host memory and go to
    /// the device in one copy (one transfer per batch, not per frame).
    pub fn preprocess(&self, images: &[RgbImage]) -> Result<Tensor> {
        if images.is_empty() {
            return Err(Error::Invalid("at least one frame is needed".into()));
        }
        let px = images
            .iter()
            .map(|im| self.preprocessor.forward(im, &Device::Cpu))
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::stack(&px, 0)?.to_device(&self.device)?)
    }

    /// Pixel values `(F, 3, S, S)` → patch features and pooled tokens.
    pub fn encode_pixels(&self, pixel_values: Tensor) -> Result<EncodedFrames> {
        let patch_features = self.vision.forward(&pixel_values)?;
        let coarse = self.pooling.coarse(&patch_features)?;
        let fine = self.pooling.fine(&patch_features)?;
        Ok(EncodedFrames {
            pixel_values,
            patch_features,
            coarse,
            fine,
        })
    }

    /// Decoded frames → vision features (preprocess + tower + pooling).
    pub fn encode_images(&self, images: &[RgbImage]) -> Result<EncodedFrames> {
        self.encode_pixels(self.preprocess(images)?)
    }

    /// Text embeddings and projected visual tokens in prompt order → `(L, D)`.
    pub fn input_embeds(
        &self,
        prompt: &Prompt,
        coarse: &[&Tensor],
        fine: Option<&Tensor>,
    ) -> Result<Tensor> {
        // All visual tokens go through the projector as one matmul and all text
        // through one embedding lookup (per-frame calls are ~20x slower at full
        // width), then the rows are laid out in prompt order.
        let mut visual: Vec<&Tensor> = Vec::new();
        let mut ids: Vec<u32> = Vec::new();
        for p in &prompt.pieces {
            match p {
                Piece::Text(t) => ids.extend_from_slice(t),
                Piece::Visual(Visual::Coarse(i)) => {
                    visual.push(coarse.get(*i).ok_or_else(|| {
                        Error::Invalid(format!("prompt refers to missing history frame {i}"))
                    })?)
                }
                Piece::Visual(Visual::Fine) => visual.push(
                    fine.ok_or_else(|| Error::Invalid("prompt needs a current frame".into()))?,
                ),
            }
        }
        let projected = match visual.is_empty() {
            true => None,
            false => Some(self.projector.forward(&Tensor::cat(&visual, 0)?)?),
        };
        let text = match ids.is_empty() {
            true => None,
            false => Some(self.llm.embed(&ids)?),
        };
        // One gather of the rows of [text; visual] in prompt order: one graph
        // node, where a narrow per piece would cost training a full-size
        // gradient buffer per piece.
        let (mut vrow, mut trow, mut vk) = (ids.len(), 0usize, 0usize);
        let mut order: Vec<u32> = Vec::new();
        for p in &prompt.pieces {
            let (from, n) = match p {
                Piece::Text(t) => (&mut trow, t.len()),
                Piece::Visual(_) => {
                    let n = visual.get(vk).map_or(Ok(0), |v| v.dim(0))?;
                    vk += 1;
                    (&mut vrow, n)
                }
            };
            order.extend((*from..*from + n).map(|i| i as u32));
            *from += n;
        }
        let rows = match (text, projected) {
            (Some(t), Some(v)) => Tensor::cat(&[&t, &v], 0)?,
            (Some(t), None) => t,
            (None, Some(v)) => v,
            (None, None) => return Err(Error::Invalid("empty prompt".into())),
        };
        let n = order.len();
        Ok(rows.index_select(&Tensor::from_vec(order, n, rows.device())?, 0)?)
    }

    /// Draws the anchor noise `(M, Nw, 3)`.
    pub fn noise(&self, noise: &Noise) -> Result<Tensor> {
        let head = self.action_head.as_ref().ok_or(Error::NoActionHead)?;
        let (m, nw) = (head.config().num_anchors, head.config().num_waypoints);
        let shape = (m, nw, 3);
        match noise {
            Noise::Zero => Ok(Tensor::zeros(shape, DType::F32, &self.device)?),
            Noise::Seed(s) => {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(*s);
                let v: Vec<f32> = (0..m * nw * 3)
                    .map(|_| rand_distr::StandardNormal.sample(&mut rng))
                    .collect();
                Ok(Tensor::from_vec(v, shape, &self.device)?)
            }
            Noise::Given(t) => {
                if t.dims() != [m, nw, 3] {
                    return Err(Error::Invalid(format!(
                        "noise must be ({m}, {nw}, 3), got {:?}",
                        t.dims()
                    )));
                }
                Ok(t.to_dtype(DType::F32)?.to_device(&self.device)?)
            }
        }
    }

    /// One tracking step. `history`: the frames before the current one, oldest
    /// first (only the last `history_frames` are used); `current`: frame T.
    pub fn track(
        &self,
        history: &[FrameTokens],
        current: &FrameTokens,
        instruction: &str,
        noise: &Noise,
    ) -> Result<TrackOutput> {
        let req = TrackRequest {
            history,
            current,
            instruction,
            noise: noise.clone(),
        };
        self.track_batch(std::slice::from_ref(&req))?
            .pop()
            .ok_or_else(|| Error::Invalid("empty batch".into()))
    }

    /// Token count of the tracking prompt for `history` frames (before any
    /// vision work), for early "too long" checks.
    pub fn track_prompt_len(&self, history: usize, instruction: &str) -> Result<usize> {
        let p = self
            .prompts
            .track(history.min(self.config.history_frames), instruction)?;
        self.check_len(p.len(), 0)?;
        Ok(p.len())
    }

    /// Token count of the VQA prompt over `frames` coarse frames, checking the
    /// question (non-empty, no marker tokens, fits the context with the answer).
    pub fn vqa_prompt_len(&self, frames: usize, question: &str) -> Result<usize> {
        let p = self.prompts.vqa(frames, question)?;
        self.check_len(p.len(), self.config.max_new_tokens)?;
        Ok(p.len())
    }

    /// Several tracking steps (e.g. of different sessions) through the LLM and
    /// the action head as one left-padded batch; each output equals its own
    /// [`TrackVla::track`] (padding is masked and RoPE is relative). Stage
    /// times are those of the whole batch.
    pub fn track_batch<H: HistoryTokens>(
        &self,
        reqs: &[TrackRequest<'_, H>],
    ) -> Result<Vec<TrackOutput>> {
        self.track_batch_until(reqs, None)
    }

    /// [`TrackVla::track_batch`] that stops between the LLM and the action
    /// head with [`Error::DeadlineExceeded`] when `deadline` has passed, so a
    /// late batch does not also pay for the action head.
    pub fn track_batch_until<H: HistoryTokens>(
        &self,
        reqs: &[TrackRequest<'_, H>],
        deadline: Option<Instant>,
    ) -> Result<Vec<TrackOutput>> {
        let head = self.action_head.as_ref().ok_or(Error::NoActionHead)?;
        if reqs.is_empty() {
            return Ok(Vec::new());
        }
        let t0 = Instant::now();
        let mut prompts = Vec::with_capacity(reqs.len());
        let mut embeds = Vec::with_capacity(reqs.len());
        for r in reqs {
            let window = &r.history[r.history.len().saturating_sub(self.config.history_frames)..];
            let prompt = self.prompts.track(window.len(), r.instruction)?;
            self.check_len(prompt.len(), 0)?;
            let coarse: Vec<&Tensor> = window.iter().map(|f| f.coarse()).collect();
            embeds.push(self.input_embeds(&prompt, &coarse, Some(&r.current.fine))?);
            prompts.push(prompt);
        }
        let (h, _) = self.llm.forward_sequences(&embeds)?;
        let h = h.ok_or_else(|| Error::Invalid("empty batch".into()))?;
        let l = h.dim(1)?;
        let cond = h.narrow(1, l - 1, 1)?.squeeze(1)?;
        self.stage_boundary()?;
        let llm_ms = ms(t0);
        if deadline.is_some_and(|d| Instant::now() >= d) {
            return Err(Error::DeadlineExceeded {
                stage: "after the LLM",
            });
        }

        let t1 = Instant::now();
        let noises = reqs
            .iter()
            .map(|r| self.noise(&r.noise))
            .collect::<Result<Vec<_>>>()?;
        let out = head.sample(&cond, &Tensor::stack(&noises, 0)?)?;
        self.stage_boundary()?;
        let action_ms = ms(t1);
        let mut res = Vec::with_capacity(reqs.len());
        for (b, ((prompt, input_embeds), noise)) in
            prompts.iter().zip(embeds).zip(noises).enumerate()
        {
            let trajectories = out.trajectories.get(b)?.to_dtype(DType::F32)?;
            let scores = out.scores.get(b)?.to_dtype(DType::F32)?;
            let best_index = out.best.get(b).copied().unwrap_or(0);
            let best = trajectories
                .get(best_index)?
                .to_vec2::<f32>()?
                .into_iter()
                .map(|w| [w[0], w[1], w[2]])
                .collect();
            let best_score = scores.get(best_index)?.to_scalar::<f32>()?;
            res.push(TrackOutput {
                best,
                best_index,
                best_score,
                prompt_ids: prompt.token_ids(),
                input_embeds,
                last_hidden: cond.get(b)?,
                noise,
                trajectories,
                scores,
                times: StageTimes { llm_ms, action_ms },
            });
        }
        Ok(res)
    }

    fn check_len(&self, prompt_len: usize, extra: usize) -> Result<()> {
        let limit = self.config.llm.max_position_embeddings;
        if prompt_len + extra > limit {
            return Err(Error::PromptTooLong {
                tokens: prompt_len + extra,
                limit,
            });
        }
        Ok(())
    }

    /// Greedy answer to `question` over `frames` (all coarse, oldest first).
    pub fn vqa<F: HistoryTokens>(&self, frames: &[F], question: &str) -> Result<VqaOutput> {
        let prompt = self.prompts.vqa(frames.len(), question)?;
        self.check_len(prompt.len(), self.config.max_new_tokens)?;
        let coarse: Vec<&Tensor> = frames.iter().map(|f| f.coarse()).collect();
        let t0 = Instant::now();
        let input_embeds = self.input_embeds(&prompt, &coarse, None)?;
        let answer_ids = self
            .llm
            .generate_greedy(&input_embeds, self.config.max_new_tokens)?;
        let text_ids: Vec<u32> = answer_ids
            .iter()
            .copied()
            .filter(|&i| i != self.config.llm.eos_token_id)
            .collect();
        let answer = self
            .tokenizer()
            .decode(&text_ids, true)
            .map_err(|e| Error::Tokenizer(e.to_string()))?;
        Ok(VqaOutput {
            answer: answer.trim().to_string(),
            answer_ids,
            prompt_ids: prompt.token_ids(),
            input_embeds,
            times: StageTimes {
                llm_ms: ms(t0),
                action_ms: 0.0,
            },
        })
    }
}

/// The SPEC §3 dump of one tracking step, as f32 tensors (ids as i64).
pub fn track_dump(enc: &EncodedFrames, out: &TrackOutput) -> Result<HashMap<String, Tensor>> {
    let f32 = |t: &Tensor| t.to_dtype(DType::F32);
    let n = enc.fine.dim(0)?;
    let mut m = HashMap::new();
    m.insert("vision.pixel_values".into(), f32(&enc.pixel_values)?);
    m.insert("vision.patch_features".into(), f32(&enc.patch_features)?);
    m.insert("pool.coarse".into(), f32(&enc.coarse)?);
    m.insert("pool.fine".into(), f32(&enc.fine.get(n - 1)?)?);
    let ids = Tensor::new(out.prompt_ids.as_slice(), &Device::Cpu)?;
    m.insert("prompt.token_ids".into(), ids);
    m.insert("llm.input_embeds".into(), f32(&out.input_embeds)?);
    m.insert("llm.last_hidden".into(), f32(&out.last_hidden)?);
    m.insert("action.noise".into(), f32(&out.noise)?);
    m.insert("action.trajectories".into(), out.trajectories.clone());
    m.insert("action.scores".into(), out.scores.clone());
    m.insert("action.best".into(), out.trajectories.get(out.best_index)?);
    Ok(m)
}
