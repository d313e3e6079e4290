//! Simulator tests: EVT-Bench metric definitions on hand-built step
//! sequences, determinism from a seed, the expert's success on every task,
//! the baseline against standing still, the dataset writer and the HTTP
//! client used by `eval --server`.

use trackvla::control::{Pose2, PurePursuit, PurePursuitConfig};
use trackvla::sim::baseline::{classify, parse_instruction};
use trackvla::sim::episode::{episode_seed, EpisodeSpec, Sim, SimConfig, Task};
use trackvla::sim::eval::{evaluate, Batch, EpisodeResult, RunOptions};
use trackvla::sim::metrics::{judge_steps, EndReason, StepObs, Summary, LOST_STEPS};
use trackvla::sim::people::NamedColor;
use trackvla::sim::policy::{BaselinePolicy, ExpertPolicy, Policy, StandStill};
use trackvla::sim::render::{encode_jpeg, Renderer};

fn obs(distance: f32, facing: bool) -> StepObs {
    StepObs {
        distance,
        facing,
        collision: false,
        target_done: false,
    }
}

#[test]
fn tracked_requires_distance_and_facing() {
    assert!(obs(2.0, true).tracked());
    assert!(obs(3.0, true).tracked());
    assert!(!obs(3.01, true).tracked());
    assert!(!obs(1.0, false).tracked());
    // TR = tracked / all steps.
    let steps = [
        obs(2.0, true),
        obs(2.0, false),
        obs(3.5, true),
        obs(2.5, true),
    ];
    let m = judge_steps(&steps, 4);
    assert_eq!(m.steps, 4);
    assert_eq!(m.tracked_steps, 2);
    assert!((m.tr - 0.5).abs() < 1e-6);
    assert_eq!(m.end, EndReason::StepLimit);
    assert!(m.success, "ends at 2.5 m facing the target");
}

#[test]
fn success_is_judged_at_the_end() {
    let mut steps = vec![obs(2.0, true); 10];
    steps.push(StepObs {
        target_done: true,
        ..obs(0.9, true)
    });
    let m = judge_steps(&steps, 100);
    assert_eq!(m.end, EndReason::TargetArrived);
    assert!(!m.success, "0.9 m is too close");
    steps.pop();
    steps.push(StepObs {
        target_done: true,
        ..obs(2.9, false)
    });
    assert!(!judge_steps(&steps, 100).success, "not facing");
    steps.pop();
    steps.push(StepObs {
        target_done: true,
        ..obs(1.0, true)
    });
    let m = judge_steps(&steps, 100);
    assert!(m.success && m.end == EndReason::TargetArrived);
    assert_eq!(m.steps, 11);
}

#[test]
fn lost_after_twenty_far_steps() {
    let mut steps = vec![obs(2.0, true); 5];
    steps.extend(vec![obs(4.5, true); LOST_STEPS - 1]);
    steps.push(obs(3.9, true)); // resets the run
    steps.extend(vec![obs(4.1, false); LOST_STEPS]);
    steps.extend(vec![obs(2.0, true); 10]); // never reached
    let m = judge_steps(&steps, 1000);
    assert_eq!(m.end, EndReason::Lost);
    assert_eq!(m.steps, 5 + LOST_STEPS + LOST_STEPS);
    assert!(!m.success);
    // Exactly 4 m is not "more than 4 m".
    let m = judge_steps(&vec![obs(4.0, true); 50], 50);
    assert_eq!(m.end, EndReason::StepLimit);
}

#[test]
fn collision_ends_and_fails() {
    let mut steps = vec![obs(2.0, true); 3];
    steps.push(StepObs {
        collision: true,
        ..obs(2.0, true)
    });
    steps.push(obs(2.0, true));
    let m = judge_steps(&steps, 100);
    assert_eq!(m.end, EndReason::Collision);
    assert!(m.collision && !m.success);
    assert_eq!(m.steps, 4);
    let s = Summary::of(&[m, judge_steps(&[obs(2.0, true)], 1)]);
    assert_eq!((s.sr, s.cr), (0.5, 0.5));
}

#[test]
fn episodes_and_frames_are_deterministic() {
    for task in [Task::Stt, Task::Dt, Task::At] {
        let seed = episode_seed(42, 3);
        let a = EpisodeSpec::generate(task, seed);
        let b = EpisodeSpec::generate(task, seed);
        assert_eq!(a.instruction, b.instruction);
        assert_eq!(a.people, b.people);
        assert_eq!(a.world.cells, b.world.cells);
        assert_eq!(a.robot_start, b.robot_start);
        let mut sa = Sim::new(a, SimConfig::default());
        let mut sb = Sim::new(b, SimConfig::default());
        let mut ea = trackvla::sim::expert::Expert::default();
        let mut eb = trackvla::sim::expert::Expert::default();
        for _ in 0..30 {
            let (wa, wb) = (ea.act(&sa), eb.act(&sb));
            assert_eq!(wa, wb);
            assert_eq!(sa.apply(&wa), sb.apply(&wb));
        }
        let mut r = Renderer::new(SimConfig::default().camera);
        let fa = encode_jpeg(&r.render(&sa.spec.world, sa.robot, &sa.figures()), 80).unwrap();
        let fb = encode_jpeg(&r.render(&sb.spec.world, sb.robot, &sb.figures()), 80).unwrap();
        assert_eq!(fa, fb);
    }
    // Different seeds give different episodes.
    let a = EpisodeSpec::generate(Task::Dt, episode_seed(42, 0));
    let b = EpisodeSpec::generate(Task::Dt, episode_seed(42, 1));
    assert_ne!(a.people, b.people);
}

#[test]
fn tasks_have_their_distractors_and_instructions() {
    for i in 0..10 {
        let s = EpisodeSpec::generate(Task::Stt, episode_seed(1, i));
        assert_eq!(s.people.len(), 1);
        assert!(s.instruction.starts_with("Follow the "));
        let d = EpisodeSpec::generate(Task::Dt, episode_seed(1, i));
        assert!(d.people.len() >= 2);
        let desc = parse_instruction(&d.instruction).expect("DT names the clothes");
        assert_eq!(desc.shirt, d.people[0].appearance.shirt);
        assert_eq!(desc.pants, d.people[0].appearance.pants);
        assert!(d.people[1..]
            .iter()
            .all(|p| p.appearance.distinguishable_from(&d.people[0].appearance)));
        let a = EpisodeSpec::generate(Task::At, episode_seed(1, i));
        assert!(a.people.len() >= 2);
        assert!(a.people[1..]
            .iter()
            .all(|p| p.appearance == a.people[0].appearance));
        assert_eq!(a.instruction, "Follow the first person you see");
        // Robot starts near the target, facing it within ±30°.
        for spec in [&s, &d, &a] {
            let t = spec.people[0].route.keypoints[0];
            let r = spec.robot_start;
            let dd = ((t[0] - r.x).powi(2) + (t[1] - r.y).powi(2)).sqrt();
            assert!((1.5..=2.5).contains(&dd), "{dd}");
            let l = r.to_local(t);
            assert!(l[1].atan2(l[0]).abs() <= 30f32.to_radians() + 1e-4);
            // Each route leg is at least 3 m.
            for w in spec.people[0].route.keypoints.windows(2) {
                let seg = ((w[0][0] - w[1][0]).powi(2) + (w[0][1] - w[1][1]).powi(2)).sqrt();
                assert!(seg >= 3.0);
            }
        }
    }
}

fn run(
    task: Task,
    n: usize,
    max_steps: usize,
    make: &(dyn Fn() -> Box<dyn Policy> + Sync),
) -> Vec<EpisodeResult> {
    let cfg = SimConfig {
        max_steps,
        ..Default::default()
    };
    evaluate(
        &Batch {
            task,
            episodes: n,
            seed: 2024,
            cfg,
            opts: RunOptions::default(),
            jobs: 2,
        },
        &|| Ok(make()),
        &|_| Ok(()),
    )
    .expect("evaluation runs")
}

#[test]
fn expert_succeeds_on_every_task() {
    for task in [Task::Stt, Task::Dt, Task::At] {
        let res = run(task, 20, 300, &|| Box::new(ExpertPolicy::default()));
        let s = Summary::of(&res.iter().map(|r| r.metrics).collect::<Vec<_>>());
        eprintln!("expert {task:?}: {s:?}");
        assert!(s.sr >= 0.95, "expert SR on {task:?} is {}", s.sr);
    }
}

/// The camera-limited teacher (last sighting, velocity from sightings)
/// still tracks, but below the privileged expert: losing sight costs it.
#[test]
fn camera_expert_tracks_below_the_privileged_one() {
    let cam = run(Task::Stt, 12, 300, &|| {
        Box::new(ExpertPolicy(trackvla::sim::expert::Expert::camera()))
    });
    let full = run(Task::Stt, 12, 300, &|| Box::new(ExpertPolicy::default()));
    let sc = Summary::of(&cam.iter().map(|r| r.metrics).collect::<Vec<_>>());
    let sf = Summary::of(&full.iter().map(|r| r.metrics).collect::<Vec<_>>());
    eprintln!("camera expert {sc:?}, expert {sf:?}");
    assert!(sc.sr >= 0.3 && sc.tr > 0.6, "camera expert {sc:?}");
    assert!(sc.tr < sf.tr, "camera {sc:?} vs privileged {sf:?}");
    // Without extrapolation it still follows, from the last sighting alone.
    let re = run(Task::Stt, 12, 300, &|| {
        Box::new(ExpertPolicy(trackvla::sim::expert::Expert::reactive()))
    });
    let sr = Summary::of(&re.iter().map(|r| r.metrics).collect::<Vec<_>>());
    eprintln!("reactive expert {sr:?}");
    assert!(
        sr.tr > 0.6 && sr.tr < sf.tr,
        "reactive {sr:?} vs privileged {sf:?}"
    );
}

/// Dead reckoning an unseen target from its last seen velocity (what the
/// history frames show) recovers most of what losing sight costs the
/// reactive teacher: on 100 STT episodes of seed 1000 it measured SR 0.94
/// against 0.65, on 30 of seed 2024 0.97 against 0.63.
#[test]
fn anticipating_expert_recovers_what_losing_sight_costs() {
    use trackvla::sim::expert::Expert;
    let ant = run(Task::Stt, 30, 300, &|| {
        Box::new(ExpertPolicy(Expert::anticipating()))
    });
    let re = run(Task::Stt, 30, 300, &|| {
        Box::new(ExpertPolicy(Expert::reactive()))
    });
    let sa = Summary::of(&ant.iter().map(|r| r.metrics).collect::<Vec<_>>());
    let sr = Summary::of(&re.iter().map(|r| r.metrics).collect::<Vec<_>>());
    eprintln!("anticipating {sa:?}, reactive {sr:?}");
    assert!(sa.sr >= 0.85, "anticipating expert {sa:?}");
    assert!(
        sa.sr >= sr.sr + 0.15,
        "anticipating {sa:?} vs reactive {sr:?}"
    );
}

#[test]
fn eval_does_not_depend_on_jobs() {
    let cfg = SimConfig {
        max_steps: 100,
        ..Default::default()
    };
    let go = |jobs| {
        evaluate(
            &Batch {
                task: Task::Dt,
                episodes: 4,
                seed: 5,
                cfg,
                opts: RunOptions::default(),
                jobs,
            },
            &|| Ok(Box::new(ExpertPolicy::default()) as Box<dyn Policy>),
            &|_| Ok(()),
        )
        .unwrap()
        .into_iter()
        .map(|r| r.metrics)
        .collect::<Vec<_>>()
    };
    assert_eq!(go(1), go(2));
}

#[test]
fn baseline_beats_standing_still_on_stt() {
    let base = run(Task::Stt, 8, 150, &|| Box::new(BaselinePolicy::default()));
    let still = run(Task::Stt, 8, 150, &|| Box::new(StandStill));
    let sb = Summary::of(&base.iter().map(|r| r.metrics).collect::<Vec<_>>());
    let ss = Summary::of(&still.iter().map(|r| r.metrics).collect::<Vec<_>>());
    eprintln!("baseline {sb:?} standstill {ss:?}");
    assert!(sb.tr > ss.tr + 0.2, "TR {} vs {}", sb.tr, ss.tr);
    assert!(sb.sr > ss.sr, "SR {} vs {}", sb.sr, ss.sr);
}

#[test]
fn colour_classes_of_the_palette() {
    for c in NamedColor::ALL {
        let [r, g, b] = c.rgb().map(|v| (v * 255.0) as u8);
        assert_eq!(classify(r, g, b), c as u8, "{c:?}");
    }
    let d = parse_instruction("Follow the man wearing a red shirt and blue pants").unwrap();
    assert_eq!((d.shirt, d.pants), (NamedColor::Red, NamedColor::Blue));
    assert!(parse_instruction("Follow the person").is_none());
}

#[test]
fn pure_pursuit_tracks_expert_plans_from_odometry() {
    // A robot client only has odometry: integrate the commands and feed the
    // pose relative to where the plan was issued.
    let mut pp = PurePursuit::new(PurePursuitConfig::default());
    let plan: Vec<[f32; 3]> = (1..=10)
        .map(|k| {
            let t = k as f32 * 0.2;
            [t, 0.2 * t * t, 0.4 * t]
        })
        .collect();
    pp.set_plan(&plan, 0.2);
    let mut pose = Pose2::default();
    let mut tw = Default::default();
    for _ in 0..50 {
        let cmd = pp.command(pose, 0.02);
        tw = pp.cfg.limits.apply(tw, cmd, 0.02);
        pose = trackvla::control::integrate(pose, tw, 0.02);
    }
    let [x, y, _] = plan[4];
    assert!(
        ((pose.x - x).powi(2) + (pose.y - y).powi(2)).sqrt() < 0.25,
        "{pose:?}"
    );
}

#[test]
fn dataset_is_deterministic() {
    use trackvla::sim::dataset::{write_dataset, DatasetOptions};
    let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
    let mut outs = Vec::new();
    for d in &dirs {
        let opts = DatasetOptions {
            tasks: vec![Task::Dt],
            episodes: 1,
            seed: 9,
            out: d.path().to_path_buf(),
            stride: 10,
            history: 4,
            cfg: SimConfig {
                max_steps: 40,
                ..Default::default()
            },
        };
        let sum = write_dataset(&opts, &|| {}).unwrap();
        assert!(sum.samples >= 1 && sum.vqa >= 1 && sum.frames >= 1);
        let s = std::fs::read_to_string(d.path().join("samples.jsonl")).unwrap();
        let v = std::fs::read_to_string(d.path().join("vqa.jsonl")).unwrap();
        let f = std::fs::read(d.path().join("dt_00000/0000.jpg")).unwrap();
        outs.push((s, v, f));
    }
    assert_eq!(outs[0], outs[1]);
    let first: serde_json::Value = serde_json::from_str(outs[0].0.lines().next().unwrap()).unwrap();
    assert_eq!(first["waypoints"].as_array().unwrap().len(), 10);
    assert!(first["instruction"].as_str().unwrap().contains("shirt"));
}

#[test]
fn server_policy_speaks_the_session_api() {
    use std::io::{Read, Write};
    use trackvla::sim::http::ServerPolicy;
    use trackvla::sim::policy::Observation;
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let server = std::thread::spawn(move || {
        let mut seen = Vec::new();
        for _ in 0..3 {
            let (mut s, _) = listener.accept().unwrap();
            let mut buf = vec![0u8; 1 << 20];
            let mut got = Vec::new();
            // Read headers and the announced body.
            loop {
                let n = s.read(&mut buf).unwrap();
                got.extend_from_slice(&buf[..n]);
                if let Some(end) = got.windows(4).position(|w| w == b"\r\n\r\n") {
                    let head = String::from_utf8_lossy(&got[..end]).to_string();
                    let len: usize = head
                        .lines()
                        .find_map(|l| l.strip_prefix("Content-Length: "))
                        .and_then(|v| v.trim().parse().ok())
                        .unwrap_or(0);
                    if got.len() >= end + 4 + len {
                        break;
                    }
                }
            }
            let line = String::from_utf8_lossy(&got)
                .lines()
                .next()
                .unwrap()
                .to_string();
            let body = if line.starts_with("POST /v1/sessions ") {
                r#"{"session_id":"abc"}"#.to_string()
            } else if line.starts_with("POST /v1/sessions/abc/frames") {
                r#"{"session_id":"abc","frame_index":0,"waypoints":[[0.5,0.1,0.2],[1.0,0.2,0.3]],"dt":0.2,"score":1.0,"anchor":3,"timing_ms":{"decode":0,"vision":0,"llm":0,"action":0,"total":0}}"#.to_string()
            } else {
                String::new()
            };
            let status = if body.is_empty() {
                "204 No Content"
            } else {
                "200 OK"
            };
            write!(
                s,
                "HTTP/1.1 {status}\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n{body}",
                body.len()
            )
            .unwrap();
            seen.push(line);
        }
        seen
    });
    let spec = EpisodeSpec::generate(Task::Stt, 1);
    let sim = Sim::new(spec, SimConfig::default());
    let mut p = ServerPolicy::new(&format!("http://127.0.0.1:{port}"), None).unwrap();
    p.reset("Follow the person", 7).unwrap();
    let w = p
        .act(&Observation {
            step: 0,
            jpeg: Some(b"\xff\xd8fake\xff\xd9"),
            sim: &sim,
        })
        .unwrap();
    assert_eq!(w, vec![[0.5, 0.1, 0.2], [1.0, 0.2, 0.3]]);
    drop(p); // deletes the session
    let seen = server.join().unwrap();
    assert!(seen[0].starts_with("POST /v1/sessions "));
    assert!(seen[1].starts_with("POST /v1/sessions/abc/frames "));
    assert!(seen[2].starts_with("DELETE /v1/sessions/abc "));
}
