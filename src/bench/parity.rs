//! `trackvla parity`: the committed PyTorch fixtures (`tests/fixtures`,
//! written by `tools/gen_fixtures.py`) checked on any device and dtype, with
//! the bounds of the CPU parity tests (`tests/model_parity.rs`), so a GPU
//! build can be checked on a machine that has only the binary and the tree.
//!
//! Per case: every SPEC §3 tensor the fixture holds within
//! max |Δ| / max |ref| ≤ [`bound`] of the compute dtype, and the prompt ids
//! equal; in f32 also the best anchor and the greedy VQA ids equal (in half
//! precision those are reported, not required: a near tie may flip).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::device::DtypeArg;
use crate::error::{Error, Result};
use crate::model::loader::{load_model, LoadOptions};
use crate::model::preprocess::{decode_image, ImageLimits};
use crate::model::{track_dump, Noise};

/// Flags of `trackvla parity`.
#[derive(clap::Args, Debug, Clone)]
pub struct ParityArgs {
    /// The fixtures folder (holds `expected/cases.json`).
    #[arg(long, default_value = "tests/fixtures")]
    pub fixtures: PathBuf,
    /// auto, cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// Compute dtype (auto: bf16 on CUDA, f32 on the CPU: the fixtures are small).
    #[arg(long, value_enum, default_value = "auto")]
    pub dtype: DtypeArg,
    /// Print the report as one JSON line (else one line per case).
    #[arg(long)]
    pub json: bool,
}

/// The relative-error bound of a compute dtype, those of the CPU parity
/// tests: 1e-4 in f32 (measured ≤ 1.1e-6 on the CPU), 3e-2 in f16 (measured
/// ≤ 7.3e-3), 0.15 in bf16 (measured ≤ 6.6e-2: bf16 keeps 8 bits of
/// mantissa against f16's 11, so ≈ 8× f16's error).
pub fn bound(dtype: DType) -> f32 {
    match dtype {
        DType::F32 | DType::F64 => 1e-4,
        DType::BF16 => 0.15,
        _ => 3e-2,
    }
}

/// One fixture case's outcome.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CaseReport {
    pub name: String,
    /// max |Δ| / max |ref| per compared tensor.
    pub rel_err: Vec<(String, f32)>,
    pub prompt_ids_equal: bool,
    /// Tracking: the fixture's best anchor chosen; VQA: the greedy ids equal.
    pub choice_equal: bool,
    pub passed: bool,
}

/// Every case of the fixtures on one device and dtype.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ParityReport {
    pub device: String,
    pub dtype: String,
    pub bound: f32,
    pub cases: Vec<CaseReport>,
    pub passed: bool,
}

fn fixture_err(path: &Path, message: impl std::fmt::Display) -> Error {
    Error::Config {
        origin: path.display().to_string(),
        message: message.to_string(),
    }
}

/// max |a − b| / max |b| (both read as f32 on the host).
fn rel_err(a: &Tensor, b: &Tensor) -> Result<f32> {
    if a.dims() != b.dims() {
        return Err(Error::Invalid(format!(
            "shape {:?} against the fixture's {:?}",
            a.dims(),
            b.dims()
        )));
    }
    let a = a
        .to_device(&Device::Cpu)?
        .to_dtype(DType::F32)?
        .flatten_all()?;
    let b = b.to_dtype(DType::F32)?.flatten_all()?;
    let diff = (a - &b)?.abs()?.max(0)?.to_scalar::<f32>()?;
    let scale = b.abs()?.max(0)?.to_scalar::<f32>()?.max(1e-12);
    Ok(diff / scale)
}

fn ids(t: &Tensor) -> Result<Vec<i64>> {
    Ok(t.to_device(&Device::Cpu)?
        .to_dtype(DType::I64)?
        .to_vec1::<i64>()?)
}

/// Runs every case of `fixtures/expected/cases.json` (see the module doc).
pub fn run_parity(fixtures: &Path, device: &Device, dtype: DType) -> Result<ParityReport> {
    let cases_path = fixtures.join("expected/cases.json");
    let text = std::fs::read_to_string(&cases_path).map_err(|e| Error::Io {
        path: cases_path.clone(),
        source: e,
    })?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| fixture_err(&cases_path, e))?;
    let cases = doc["cases"]
        .as_array()
        .ok_or_else(|| fixture_err(&cases_path, "no cases array"))?;
    let tol = bound(dtype);
    let exact = matches!(dtype, DType::F32 | DType::F64);
    let mut reports = Vec::new();
    for case in cases {
        let field = |k: &str| {
            case[k]
                .as_str()
                .map(str::to_string)
                .ok_or_else(|| fixture_err(&cases_path, format!("a case lacks `{k}`")))
        };
        let name = field("name")?;
        let exp_path = fixtures.join(field("expected")?);
        let exp: HashMap<String, Tensor> = candle_core::safetensors::load(&exp_path, &Device::Cpu)
            .map_err(|e| fixture_err(&exp_path, e))?;
        let get = |k: &str| {
            exp.get(k)
                .ok_or_else(|| fixture_err(&exp_path, format!("no tensor `{k}`")))
        };
        let ckpt = fixtures.join(field("checkpoint")?);
        let opts = LoadOptions {
            dtype,
            device: device.clone(),
            ..Default::default()
        };
        let mut m = load_model(&ckpt.display().to_string(), &opts)?;
        let images = case["frames"]
            .as_array()
            .ok_or_else(|| fixture_err(&cases_path, format!("{name}: no frames")))?
            .iter()
            .map(|f| {
                let p = fixtures.join(f.as_str().unwrap_or_default());
                let bytes = std::fs::read(&p).map_err(|e| Error::Io {
                    path: p.clone(),
                    source: e,
                })?;
                decode_image(&bytes, ImageLimits::default())
            })
            .collect::<Result<Vec<_>>>()?;
        let enc = m.encode_images(&images)?;
        let mut errs = Vec::new();
        let (prompt_ids_equal, choice_equal) = match field("kind")?.as_str() {
            "track" => {
                let toks = enc.frames()?;
                let (cur, hist) = toks
                    .split_last()
                    .ok_or_else(|| fixture_err(&cases_path, format!("{name}: no frames")))?;
                let noise = Noise::Given(get("action.noise")?.clone());
                let out = m.track(hist, cur, &field("instruction")?, &noise)?;
                let dump = track_dump(&enc, &out)?;
                for (k, want) in &exp {
                    if k == "prompt.token_ids" {
                        continue;
                    }
                    if let Some(got) = dump.get(k) {
                        errs.push((k.clone(), rel_err(got, want)?));
                    }
                }
                let want_best = get("action.scores")?.argmax(0)?.to_scalar::<u32>()? as usize;
                (
                    ids(dump.get("prompt.token_ids").ok_or_else(|| {
                        fixture_err(
                            &cases_path,
                            format!("{name}: no prompt.token_ids in the dump"),
                        )
                    })?)?
                        == ids(get("prompt.token_ids")?)?,
                    out.best_index == want_best,
                )
            }
            "vqa" => {
                if let Some(n) = case["max_new_tokens"].as_u64() {
                    m.config.max_new_tokens = n as usize;
                }
                errs.push((
                    "vision.patch_features".into(),
                    rel_err(&enc.patch_features, get("vision.patch_features")?)?,
                ));
                errs.push((
                    "pool.coarse".into(),
                    rel_err(&enc.coarse, get("pool.coarse")?)?,
                ));
                let out = m.vqa(&enc.frames()?, &field("question")?)?;
                errs.push((
                    "llm.input_embeds".into(),
                    rel_err(&out.input_embeds, get("llm.input_embeds")?)?,
                ));
                let want: Vec<i64> = ids(get("vqa.answer_ids")?)?;
                let got: Vec<i64> = out.answer_ids.iter().map(|&i| i64::from(i)).collect();
                (
                    out.prompt_ids == ids(get("prompt.token_ids")?)?,
                    got == want,
                )
            }
            other => {
                return Err(fixture_err(
                    &cases_path,
                    format!("{name}: unknown kind `{other}`"),
                ))
            }
        };
        errs.sort_by(|a, b| a.0.cmp(&b.0));
        let passed =
            prompt_ids_equal && errs.iter().all(|(_, e)| *e <= tol) && (choice_equal || !exact);
        reports.push(CaseReport {
            name,
            rel_err: errs,
            prompt_ids_equal,
            choice_equal,
            passed,
        });
    }
    Ok(ParityReport {
        device: crate::engine::device_name(device),
        dtype: dtype.as_str().to_string(),
        bound: tol,
        passed: reports.iter().all(|r| r.passed),
        cases: reports,
    })
}

/// `trackvla parity`: prints the report; an error when a case fails.
pub fn parity_main(args: ParityArgs) -> anyhow::Result<()> {
    let device = crate::device::parse_device(&args.device)?;
    // The fixtures are small models: `auto` is f32 on any CPU.
    let dtype = args.dtype.resolve(&device, None);
    let r = run_parity(&args.fixtures, &device, dtype)?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        for c in &r.cases {
            let worst = c.rel_err.iter().max_by(|a, b| a.1.total_cmp(&b.1));
            println!(
                "{:<14} {}  worst {} {:.2e} (bound {:.0e}), prompt ids {}, {} {}",
                c.name,
                if c.passed { "ok  " } else { "FAIL" },
                worst.map_or("-", |w| w.0.as_str()),
                worst.map_or(0.0, |w| w.1),
                r.bound,
                if c.prompt_ids_equal {
                    "equal"
                } else {
                    "DIFFER"
                },
                if c.name.contains("vqa") {
                    "answer ids"
                } else {
                    "best anchor"
                },
                if c.choice_equal { "equal" } else { "differ" },
            );
        }
    }
    anyhow::ensure!(
        r.passed,
        "parity on {} {} failed (see above)",
        r.device,
        r.dtype
    );
    Ok(())
}
