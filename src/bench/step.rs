//! Stage timing of one tracking step without the server (`trackvla track
//! --repeat`), for comparisons with PyTorch on the same machine.

use std::time::Instant;

use serde::{Deserialize, Serialize};

/// Median per-stage wall times of one tracking step, milliseconds.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct StepMedians {
    pub repeat: usize,
    /// Decode of the current frame's file bytes + preprocessing.
    pub preprocess: f64,
    /// Vision tower + pooling of the current frame.
    pub vision: f64,
    /// Prompt, projector, embeddings and LLM prefill.
    pub llm: f64,
    /// Action head (DDIM steps) and best-anchor selection.
    pub action: f64,
    pub total: f64,
    pub threads: Option<usize>,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Times the tracking step of `trackvla track --repeat N` without process
/// start or loading: `repeat` times, decode + preprocess `current` (file
/// bytes), encode it, and run [`crate::model::TrackVla::track`] over
/// `history`; returns the median of each stage. Used by
/// `tools/compare_pytorch.py` to compare with PyTorch on the same machine.
pub fn time_track_step(
    model: &crate::model::TrackVla,
    history: &[crate::model::FrameTokens],
    current: &[u8],
    instruction: &str,
    noise: &crate::model::Noise,
    repeat: usize,
) -> crate::Result<StepMedians> {
    use crate::model::preprocess::{decode_image, ImageLimits};
    let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
    let (mut pre, mut vis, mut llm, mut act, mut tot) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..repeat {
        let t0 = Instant::now();
        let img = decode_image(current, ImageLimits::default())?;
        let px = model.preprocess(std::slice::from_ref(&img))?;
        pre.push(ms(t0));
        let t1 = Instant::now();
        let cur = model
            .encode_pixels(px)?
            .frames()?
            .pop()
            .ok_or_else(|| crate::Error::Invalid("no frame".into()))?;
        model.stage_boundary()?;
        vis.push(ms(t1));
        let out = model.track(history, &cur, instruction, noise)?;
        llm.push(out.times.llm_ms);
        act.push(out.times.action_ms);
        tot.push(ms(t0));
    }
    Ok(StepMedians {
        repeat,
        preprocess: median(&mut pre),
        vision: median(&mut vis),
        llm: median(&mut llm),
        action: median(&mut act),
        total: median(&mut tot),
        threads: std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse().ok()),
    })
}
