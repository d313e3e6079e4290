//! `--dtype bf16` on the CPU, both paths, against the PyTorch f32 fixtures
//! of `tools/gen_fixtures.py`:
//! - the packed kernel (bf16 linear weights and inputs, f32 accumulation and
//!   f32 everywhere else; `trackvla::model::packed`), where the CPU has one;
//! - candle's bf16 (every tensor bf16), the fallback (`TRACKVLA_CPU_KERNELS=candle`).
//!
//! Bounds (max |Δ| / max |ref| per dump tensor, as the other parity tests):
//! packed [`PACKED_TOL`]; candle's bf16 has its own in tests/model_parity.rs.
//! The packed path also keeps the fixture's best anchor, its waypoints within
//! [`WAYPOINT_M`], and the VQA answer ids; each argmax check states the
//! reference's top-2 margin against the observed error, so that no verdict
//! sits on a knife edge (see [`check_vqa`]).

mod common;

use candle_core::{DType, Tensor, D};
use common::*;
use trackvla::model::loader::{load_model, LoadOptions};
use trackvla::model::packed::{self, Kernel};
use trackvla::model::{track_dump, Noise, TrackVla};

/// Relative error bound of every dump tensor on the packed path.
const PACKED_TOL: f32 = 3e-2;
/// Largest waypoint difference on the packed path, metres.
const WAYPOINT_M: f32 = 0.02;

fn load(dir: &str, dtype: DType, cpu_kernel: Option<Kernel>) -> TrackVla {
    let p = fixtures().join(dir);
    let opts = LoadOptions {
        dtype,
        cpu_kernel,
        ..Default::default()
    };
    load_model(p.to_str().unwrap(), &opts).unwrap_or_else(|e| panic!("loading {dir}: {e}"))
}

/// This CPU's kernel, or a note that the packed path cannot run here.
fn kernel() -> Option<Kernel> {
    let k = packed::detect();
    if k.is_none() {
        eprintln!("this CPU has no packed bf16 kernel: the packed path is not exercised");
    }
    k
}

fn top2(v: &[f32]) -> (usize, f32) {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[b].total_cmp(&v[a]));
    (idx[0], v[idx[0]] - v[idx[1]])
}

/// Runs a tracking case with `cpu_kernel` and checks every dump tensor
/// within `tol`; on the packed path also the anchor and waypoints.
/// Returns whether the best anchor was asserted (its margin allows it).
fn check_track(name: &str, cpu_kernel: Option<Kernel>, tol: f32) -> bool {
    let case = case(name);
    let exp = expected(case["expected"].as_str().unwrap());
    let m = load(
        case["checkpoint"].as_str().unwrap(),
        DType::BF16,
        cpu_kernel,
    );
    let enc = m.encode_images(&case_frames(&case)).unwrap();
    let toks = enc.frames().unwrap();
    let (cur, hist) = toks.split_last().unwrap();
    let noise = Noise::Given(exp["action.noise"].clone());
    let instruction = case["instruction"].as_str().unwrap();
    let out = m.track(hist, cur, instruction, &noise).unwrap();
    let dump = track_dump(&enc, &out).unwrap();
    for key in [
        "vision.patch_features",
        "pool.coarse",
        "pool.fine",
        "llm.input_embeds",
        "llm.last_hidden",
        "action.trajectories",
        "action.scores",
        "action.best",
    ] {
        let Some(want) = exp.get(key) else {
            continue;
        };
        assert_close(&format!("{name} {key}"), &dump[key], want, tol);
    }
    if cpu_kernel.is_none() {
        return false;
    }
    let scores: Vec<f32> = exp["action.scores"]
        .to_dtype(DType::F32)
        .unwrap()
        .to_vec1()
        .unwrap();
    let (want_best, margin) = top2(&scores);
    let err = max_abs_diff(&dump["action.scores"], &exp["action.scores"]);
    // The fixture's best anchor's waypoints, whichever anchor wins here.
    let traj = |t: &Tensor| t.get(want_best).unwrap();
    let dw = max_abs_diff(
        &traj(&dump["action.trajectories"]),
        &traj(&exp["action.trajectories"]),
    );
    eprintln!("{name}: anchor {want_best}'s waypoints max |Δ| {dw:.3e} m (bound {WAYPOINT_M} m)");
    assert!(dw <= WAYPOINT_M, "{name}: waypoints differ by {dw} m");
    // The best anchor cannot change where the top-2 score margin exceeds
    // twice the largest score error.
    let safe = margin > 2.0 * err;
    eprintln!(
        "{name}: score top-2 margin {margin:.3e} vs max |Δscore| {err:.3e}{}",
        if safe {
            ""
        } else {
            ": within 2× the error, best anchor not asserted"
        }
    );
    eprintln!(
        "{name}: best anchor {} (fixture {want_best})",
        out.best_index
    );
    if safe {
        assert_eq!(out.best_index, want_best, "{name}: best anchor");
    }
    safe
}

#[test]
fn packed_bf16_tracking_matches_the_f32_fixtures() {
    let Some(k) = kernel() else { return };
    let asserted = ["track_short", "track_long", "bf16_track"]
        .into_iter()
        .filter(|name| check_track(name, Some(k), PACKED_TOL))
        .count();
    assert!(
        asserted >= 1,
        "no fixture's score margin allows checking the best anchor"
    );
}

/// Logits of `m` at every position of `prompt` + `answer` (teacher forcing).
fn forced_logits(m: &TrackVla, input_embeds: &Tensor, answer: &[u32]) -> Tensor {
    let llm = m.llm();
    let ans = llm.embed(answer).unwrap();
    let x = Tensor::cat(
        &[input_embeds, &ans.to_dtype(input_embeds.dtype()).unwrap()],
        0,
    )
    .unwrap()
    .unsqueeze(0)
    .unwrap();
    let mut cache = trackvla::model::llama::KvCache::default();
    let h = llm.forward_embeds(&x, &mut cache).unwrap();
    llm.logits(&h)
        .unwrap()
        .squeeze(0)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
}

/// The VQA case `name` on the packed path against the f32 reference (which
/// tests/model_parity.rs holds to transformers): teacher-forced logits at
/// every answer position, and the greedy ids.
///
/// An argmax cannot move where the reference's top-2 margin exceeds twice
/// the largest logit error (no logit moves by more than that). The random
/// fixtures have some positions below that margin; those are reported, not
/// asserted, and the greedy ids are compared up to the first of them (past
/// it the generated prefix itself could differ).
fn check_vqa(name: &str, kernel: Kernel, min_guaranteed: usize) {
    let case = case(name);
    let exp = expected(case["expected"].as_str().unwrap());
    let want: Vec<u32> = ids(&exp["vqa.answer_ids"])
        .into_iter()
        .map(|i| i as u32)
        .collect();
    let dir = case["checkpoint"].as_str().unwrap();
    let max_new = case["max_new_tokens"].as_u64().unwrap() as usize;
    let question = case["question"].as_str().unwrap();
    let frames = case_frames(&case);

    let mut reference = load(dir, DType::F32, None);
    reference.config.max_new_tokens = max_new;
    let mut fast = load(dir, DType::BF16, Some(kernel));
    fast.config.max_new_tokens = max_new;
    let ref_out = reference
        .vqa(
            &reference.encode_images(&frames).unwrap().frames().unwrap(),
            question,
        )
        .unwrap();
    assert_eq!(
        ref_out.answer_ids, want,
        "{name}: the f32 reference answers the fixture"
    );
    let got = fast
        .vqa(
            &fast.encode_images(&frames).unwrap().frames().unwrap(),
            question,
        )
        .unwrap();

    let l = ref_out.input_embeds.dim(0).unwrap();
    let n = want.len();
    let r = forced_logits(&reference, &ref_out.input_embeds, &want[..n - 1]);
    let f = forced_logits(&fast, &got.input_embeds, &want[..n - 1]);
    let r = r.narrow(0, l - 1, n).unwrap();
    let f = f.narrow(0, l - 1, n).unwrap();
    let argmax: Vec<u32> = f.argmax(D::Minus1).unwrap().to_vec1().unwrap();
    let scale = r
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let mut guaranteed = 0;
    let mut first_open = n;
    for i in 0..n {
        let margin = top2(&r.get(i).unwrap().to_vec1::<f32>().unwrap()).1;
        let err = max_abs_diff(&f.get(i).unwrap(), &r.get(i).unwrap());
        let safe = margin > 2.0 * err;
        eprintln!(
            "{name} token {i}: top-2 margin {margin:.3} vs max |Δlogit| {err:.3} (logits up to {scale:.1}){}",
            if safe { "" } else { ": within 2× the error, not asserted" }
        );
        if safe {
            guaranteed += 1;
            assert_eq!(
                argmax[i], want[i],
                "{name} token {i}: teacher-forced argmax"
            );
        } else {
            first_open = first_open.min(i);
        }
    }
    assert!(
        guaranteed >= min_guaranteed,
        "{name}: only {guaranteed} of {n} positions have a margin above twice the error"
    );
    assert_eq!(
        got.answer_ids[..first_open.min(got.answer_ids.len())],
        want[..first_open],
        "{name}: greedy ids up to the first position without a safe margin"
    );
    eprintln!(
        "{name}: greedy ids {} the fixture's over all {n} tokens",
        if got.answer_ids == want {
            "equal"
        } else {
            "differ from"
        }
    );
}

#[test]
fn packed_bf16_vqa_answers_the_fixture_ids_where_the_margin_allows() {
    let Some(k) = kernel() else { return };
    check_vqa("vqa", k, 5);
    check_vqa("uninavid_vqa", k, 6);
}

#[test]
fn the_environment_switch_forces_candles_path() {
    let run = |env: Option<&str>| -> serde_json::Value {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_trackvla"));
        cmd.args([
            "profile", "--model", "tiny", "--device", "cpu", "--dtype", "bf16", "--repeat", "1",
            "--json",
        ]);
        cmd.env_remove(packed::KERNELS_ENV);
        if let Some(v) = env {
            cmd.env(packed::KERNELS_ENV, v);
        }
        let out = cmd.output().expect("trackvla profile runs");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8(out.stdout).unwrap();
        let line = text
            .lines()
            .rfind(|l| l.starts_with('{'))
            .expect("a JSON line");
        serde_json::from_str(line).unwrap()
    };
    let forced = run(Some("candle"));
    assert_eq!(forced["dtype"], "bf16");
    assert!(forced["cpu_kernel"].is_null(), "{forced}");
    let default = run(None);
    match packed::detect() {
        Some(k) => assert_eq!(default["cpu_kernel"], k.name(), "{default}"),
        None => assert!(default["cpu_kernel"].is_null(), "{default}"),
    }
}
