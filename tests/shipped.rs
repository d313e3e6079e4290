//! The shipped default model (`weights/tiny`, what `trackvla serve` loads
//! with no flags) really tracks: a short closed-loop run on fixed seeds the
//! optimiser never trained on, and the same checkpoint answering through the
//! server (tracking and VQA). These fail if the shipped model stops tracking.
//!
//! The thresholds come from measurement on these 10 episodes: the shipped
//! model (k2) scores SR 0.30, TR 0.721; its ancestors in the training chain k1
//! SR 0.30, TR 0.696, e1 SR 0.20, TR 0.716 and d7 SR 0.30, TR 0.533 (so TR
//! must stay above stand-still + 0.3: a fall back to d7's level fails);
//! standing still SR 0.10, TR 0.247; the seeded random checkpoint SR 0.00,
//! TR 0.16. Seed 4242 is also the training's closed-loop check that picked
//! the checkpoint, so these episodes flatter it; the model card's table uses
//! unseen seeds. The margins, and how they hold when the arithmetic rounds
//! differently, are in the test bodies.

use std::path::Path;
use std::sync::Arc;

use rand::SeedableRng;
use trackvla::model::loader::{load_model, LoadOptions};
use trackvla::sim::dataset::{in_view, questions};
use trackvla::sim::episode::{EpisodeSpec, Sim, SimConfig, Task};
use trackvla::sim::eval::{evaluate, Batch, RunOptions, JPEG_QUALITY};
use trackvla::sim::metrics::Summary;
use trackvla::sim::policy::{ModelPolicy, Policy, StandStill};
use trackvla::sim::render::{encode_jpeg, Renderer};

/// Seed of the CI episodes (training uses seeds 0..=99 and their held-out
/// derivations; the report's evaluation uses 1000+).
const CI_SEED: u64 = 4242;

fn shipped() -> Arc<trackvla::model::TrackVla> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/tiny");
    Arc::new(
        load_model(&dir.display().to_string(), &LoadOptions::default())
            .expect("weights/tiny loads"),
    )
}

fn run(task: Task, episodes: usize, make: &trackvla::sim::eval::PolicyFactory) -> Summary {
    let batch = Batch {
        task,
        episodes,
        seed: CI_SEED,
        cfg: SimConfig::default(),
        opts: RunOptions { keep_frames: false },
        jobs: 2,
    };
    let r = evaluate(&batch, make, &|_| Ok(())).expect("episodes run");
    Summary::of(&r.iter().map(|r| r.metrics).collect::<Vec<_>>())
}

#[test]
fn shipped_model_tracks_in_closed_loop() {
    let model = shipped();
    let m = model.clone();
    let s = run(Task::Stt, 10, &move || {
        Ok(Box::new(ModelPolicy::new(m.clone())) as Box<dyn Policy>)
    });
    let still = run(Task::Stt, 10, &|| {
        Ok(Box::new(StandStill) as Box<dyn Policy>)
    });
    eprintln!(
        "STT, 10 episodes, seed {CI_SEED}: model SR {:.2} TR {:.3}; stand-still SR {:.2} TR {:.3}",
        s.sr, s.tr, still.sr, still.tr
    );
    assert!(
        s.sr >= 0.1,
        "shipped model SR {:.2} < 0.1 on 10 STT episodes",
        s.sr
    );
    assert!(
        s.tr > still.tr + 0.3,
        "TR {:.3} vs stand-still {:.3}",
        s.tr,
        still.tr
    );
}

#[test]
fn shipped_model_answers_through_the_server() {
    use trackvla::server::{run as serve, AppState, ServerConfig};
    let model = shipped();
    // A simulator frame with one person, slightly right of centre.
    let spec = EpisodeSpec::generate(Task::Stt, CI_SEED);
    let instruction = spec.instruction.clone();
    let sim = Sim::new(spec, SimConfig::default());
    let mut renderer = Renderer::new(SimConfig::default().camera);
    let img = renderer.render(&sim.spec.world, sim.robot, &sim.figures());
    let jpeg = encode_jpeg(&img, JPEG_QUALITY).unwrap();

    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let state = AppState::new(model, ServerConfig::default()).unwrap();
        let (stop, rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(serve(listener, state, async move {
            let _ = rx.await;
        }));
        let http = reqwest::Client::new();
        let base = format!("http://{addr}");
        let r = http
            .post(format!("{base}/v1/sessions"))
            .json(&serde_json::json!({ "instruction": instruction }))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), reqwest::StatusCode::CREATED);
        let v: serde_json::Value = r.json().await.unwrap();
        let id = v["session_id"].as_str().unwrap().to_string();
        let mut last = serde_json::Value::Null;
        for _ in 0..3 {
            let r = http
                .post(format!("{base}/v1/sessions/{id}/frames"))
                .body(jpeg.clone())
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), reqwest::StatusCode::OK);
            last = r.json().await.unwrap();
        }
        let wps = last["waypoints"].as_array().expect("waypoints");
        assert_eq!(wps.len(), 10);
        // The plan is the teacher's on this state: the person stands 2.0 m
        // ahead, slightly right, so the expert steps 0.28 m forward and turns
        // right by 0.33 rad (its first and last waypoints coincide). Every
        // teacher (privileged, reactive, anticipating) plans the same here.
        // Tolerance 0.25 m: a stand-still plan is 0.30 m off (k2 measured
        // 0.02 m at the first waypoint, 0.14 m at the last; yaw 0.09 and 0.00 rad off).
        let want = trackvla::sim::expert::Expert::default().act(&sim);
        for k in [0, 9] {
            let w = wps[k].as_array().expect("waypoint");
            let (x, y, yaw) = (
                w[0].as_f64().unwrap() as f32,
                w[1].as_f64().unwrap() as f32,
                w[2].as_f64().unwrap() as f32,
            );
            let [ex, ey, eyaw] = want[k];
            let off = ((x - ex).powi(2) + (y - ey).powi(2)).sqrt();
            assert!(
                off < 0.25,
                "waypoint {k} ({x:.2}, {y:.2}) is {off:.2} m from the expert's ({ex:.2}, {ey:.2})"
            );
            assert!(
                (yaw - eyaw).abs() < 0.3,
                "waypoint {k} yaw {yaw:.2} vs the expert's {eyaw:.2}"
            );
        }
        // The simulator's recognition questions about this view, answered by
        // the server from the session's frames. The model answers 71.2 % of
        // held-out questions over such windows (REPORT.md) and 4 of these 4
        // (e1 and k1 4, d7 3); at least half must be right.
        let qs = questions(
            &sim,
            &in_view(&sim),
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
        );
        assert!(qs.len() >= 4, "{qs:?}");
        let mut right = 0;
        for (q, truth) in &qs {
            let r = http
                .post(format!("{base}/v1/sessions/{id}/vqa"))
                .json(&serde_json::json!({ "question": q }))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), reqwest::StatusCode::OK);
            let v: serde_json::Value = r.json().await.unwrap();
            let answer = v["answer"].as_str().expect("answer").to_string();
            eprintln!("{q} -> {answer:?} (truth {truth:?})");
            right += usize::from(answer == *truth);
        }
        assert!(
            2 * right >= qs.len(),
            "{right} of {} answers right",
            qs.len()
        );
        let _ = stop.send(());
        task.await.unwrap().unwrap();
    });
}
