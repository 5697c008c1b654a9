//! The baseline agent kinds (GCBC, GCIVL, GCIQL, HIQL) end to end through the `qphil` binary: train each
//! on a small point-maze dataset, record the kind, keep it on `--resume`, evaluate in process
//! and through two worker processes with the same episodes, refuse QPHIL-only flags.

use std::path::Path;
use std::process::Command;

fn qphil(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_qphil")).args(args).output().expect("run qphil");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Trains `kind` with `config` (TOML) on a small dataset and checks the run and its
/// evaluation; `metric` must appear in `metrics.csv`. Each call has a folder of its own (the
/// kind and the settings name it), as the tests run side by side.
fn train_and_evaluate(kind: &str, config: &str, metric: &str) {
    let tag: u32 = config.bytes().fold(17, |h, b| h.wrapping_mul(31).wrapping_add(b as u32));
    let dir = std::env::temp_dir().join(format!("qphil-{kind}-{tag:08x}-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("pm.npz");
    let collect = ["collect", "pointmaze-medium", "--style", "diverse", "--episodes", "100", "--seed", "0"];
    let (ok, _, err) = qphil(&[&collect[..], &["--out", s(&data)]].concat());
    assert!(ok, "{err}");
    let cfg = dir.join("config.toml");
    std::fs::write(&cfg, config).unwrap();
    let run = dir.join("run");
    let train = ["train", kind, "--dataset", s(&data), "--out", s(&run), "--config", s(&cfg)];
    let (ok, out, err) = qphil(&train);
    assert!(ok, "{out}{err}");
    assert_eq!(std::fs::read_to_string(run.join("agent.json")).unwrap(), format!("{{\"kind\":\"{kind}\"}}\n"));
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert!(metrics.contains(metric), "{metrics}");
    let (ok, out, _) = qphil(&[&train[..], &["--resume"]].concat());
    assert!(ok && out.contains("kept from an earlier run"), "{out}");
    let (ok, out, _) = qphil(&["train", kind, "--dataset", "x", "--out", "y", "--print-config"]);
    assert!(ok && out.contains("# ") && out.contains("actor_std = 1.0"), "{out}");

    let eval = |extra: &[&str], out: &Path| {
        let base = ["eval", "--checkpoint", s(&run), "--env", "pointmaze-medium", "--pairs", "60", "--seed", "3"];
        qphil(&[&base[..], extra, &["--out", s(out)]].concat())
    };
    let (a, b) = (dir.join("in-process.json"), dir.join("workers.json"));
    let (ok, _, err) = eval(&[], &a);
    assert!(ok, "{err}");
    let (ok, _, err) = eval(&["--workers", "2", "--envs-per-worker", "4"], &b);
    assert!(ok, "{err}");
    let read = |p: &Path| -> serde_json::Value { serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap() };
    let (ra, rb) = (read(&a), read(&b));
    assert_eq!(ra["episodes"], rb["episodes"], "the same episodes on both paths");
    assert!(ra["policy"].as_str().unwrap().starts_with(&format!("{kind} ")), "{}", ra["policy"]);
    assert_eq!(ra["episodes"].as_array().unwrap().len(), 60);
    assert!(ra.get("diagnostics").is_none(), "no plans, no plan diagnostics");
    let m = &ra["failure_motion"];
    let count = |k: &str| m[k].as_u64().unwrap_or_else(|| panic!("failure_motion.{k} in {m}"));
    let failed = 60 - ra["successes"].as_u64().unwrap() - ra["physics_errors"].as_u64().unwrap();
    assert_eq!(count("failures"), failed, "{m}");
    assert_eq!(count("in_goal_cell") + count("stalled") + count("moving") + count("unclassified"), failed, "{m}");
    for e in ra["episodes"].as_array().unwrap() {
        let long = e["steps"].as_u64().unwrap() >= 200;
        assert_eq!(e.get("position_before_end").is_some(), long, "{e}");
    }
    let (ok, _, err) = eval(&["--replan", "1"], &a);
    assert!(!ok && err.contains(&format!("{kind} makes no plans")), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn gcbc_trains_and_evaluates_through_both_paths() {
    train_and_evaluate("gcbc", "steps = 600\n", "actor,600,actor/loss");
}

#[test]
fn gcivl_trains_and_evaluates_through_both_paths() {
    train_and_evaluate(
        "gcivl",
        "goal = \"observation\"\n[iql]\nsteps = 400\nhidden = [64, 64]\n",
        "policy,400,value/loss",
    );
}

#[test]
fn gciql_trains_and_evaluates_through_both_paths() {
    train_and_evaluate("gciql", "steps = 300\nhidden = [64, 64]\n", "policy,300,critic/loss");
}

#[test]
fn hiql_trains_and_evaluates_through_both_paths() {
    // Whole-observation goals (OGBench's), so evaluation goals are the resting pose at the goal.
    let config = "steps = 300\ngoal = \"observation\"\nvalue_hidden = [64, 64]\nactor_hidden = [64, 64]\n";
    train_and_evaluate("hiql", config, "policy,300,high_actor/loss");
}

#[test]
fn hiql_without_representation_trains_and_evaluates_through_both_paths() {
    let config = "steps = 300\nuse_rep = false\ngoal = \"position\"\nvalue_hidden = [64]\nactor_hidden = [64]\n";
    train_and_evaluate("hiql", config, "policy,300,low_actor/adv");
}

/// `--save-every N` keeps run folders of the checkpoints at N, 2N, ... that evaluation reads,
/// each the checkpoint a run of that many steps trains (the schedule does not depend on the
/// step count), so one run gives a learning curve.
#[test]
fn save_every_keeps_the_checkpoints_a_shorter_run_trains() {
    let dir = std::env::temp_dir().join(format!("qphil-save-every-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("pm.npz");
    let collect = ["collect", "pointmaze-medium", "--style", "diverse", "--episodes", "50", "--seed", "0"];
    let (ok, _, err) = qphil(&[&collect[..], &["--out", s(&data)]].concat());
    assert!(ok, "{err}");
    let train = |steps: usize, out: &Path, extra: &[&str]| {
        let cfg = dir.join(format!("gcbc-{steps}.toml"));
        std::fs::write(&cfg, format!("steps = {steps}\nhidden = [32, 32]\n")).unwrap();
        let args = ["train", "gcbc", "--dataset", s(&data), "--out", s(out), "--config", s(&cfg)];
        let (ok, out, err) = qphil(&[&args[..], extra].concat());
        assert!(ok, "{out}{err}");
    };
    let long = dir.join("long");
    train(300, &long, &["--save-every", "100"]);
    let short = dir.join("short");
    train(200, &short, &[]);
    let names: Vec<String> = {
        let mut v: Vec<String> = std::fs::read_dir(&long)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("steps-"))
            .collect();
        v.sort();
        v
    };
    assert_eq!(names, ["steps-100", "steps-200"], "the last step is the folder's own checkpoint");
    let snap = long.join("steps-200");
    // The same tensors (the metadata differs: it records each run's step count).
    let tensors = |p: &Path| {
        let b = std::fs::read(p).unwrap();
        let header = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
        b[8 + header..].to_vec()
    };
    let (a, b) = (tensors(&snap.join("actor.safetensors")), tensors(&short.join("actor.safetensors")));
    assert!(a == b && !a.is_empty(), "the 200-step snapshot differs from a 200-step run");
    assert_eq!(std::fs::read(snap.join("agent.json")).unwrap(), std::fs::read(long.join("agent.json")).unwrap());
    let results = dir.join("r.json");
    let eval = ["eval", "--checkpoint", s(&snap), "--env", "pointmaze-medium", "--pairs", "10", "--out", s(&results)];
    let (ok, _, err) = qphil(&eval);
    assert!(ok, "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The failure breakdown of an agent's report, on hand-made episodes in the U maze:
/// distances to the goal's cell (3, 1) are 6, 5, 4, 3, 2, 1 along the U from (1, 1).
#[test]
fn failures_split_into_goal_cell_stalled_and_moving() {
    use qphil::eval::{EpisodeResult, FailureMotion};
    let maze = sim_workers::Maze::named("umaze").unwrap();
    let episode = |success: bool, physics_error: bool, before: Option<[f32; 2]>, end: [f32; 2]| EpisodeResult {
        task_id: 0,
        group: 0,
        start: [0.0, 0.0],
        goal: [0.0, 8.0],
        success,
        steps: 1000,
        final_distance: 1.0,
        physics_error,
        final_position: end,
        plan: None,
        position_before_end: before,
    };
    let episodes = [
        episode(true, false, Some([4.0, 8.0]), [0.1, 8.0]), // a success: not a failure
        episode(false, true, Some([0.0, 0.0]), [0.0, 0.0]), // a physics error: left out
        episode(false, false, Some([4.0, 8.0]), [0.5, 8.7]), // in the goal's cell
        episode(false, false, Some([0.0, 0.0]), [8.0, 0.5]), // 6 -> 4 cells: moving
        episode(false, false, Some([8.0, 4.0]), [8.0, 8.0]), // 3 -> 2 cells: moving
        episode(false, false, Some([4.0, 0.0]), [4.5, 0.3]), // 5 -> 5: stalled
        episode(false, false, Some([8.0, 0.0]), [4.0, 0.0]), // 4 -> 5, walked away: stalled
        episode(false, false, None, [4.0, 0.0]),            // too short to tell
        episode(false, false, Some([-9.0, 0.0]), [4.0, 0.0]), // off the grid
    ];
    let m = FailureMotion::of(&maze, &episodes).unwrap();
    assert_eq!(m, FailureMotion { failures: 7, in_goal_cell: 1, stalled: 2, moving: 2, unclassified: 2 });
    let expert: Vec<EpisodeResult> =
        episodes.iter().map(|e| EpisodeResult { position_before_end: None, ..e.clone() }).collect();
    assert_eq!(FailureMotion::of(&maze, &expert), None, "no positions recorded, no breakdown");
}

/// `standardize = false` feeds states and goals raw (OGBench's way): the checkpoint holds the
/// identity standardiser (QPHIL: in both policies), the default run the dataset's mean and
/// spread; both evaluate.
#[test]
fn standardize_false_trains_on_raw_inputs() {
    let dir = std::env::temp_dir().join(format!("qphil-raw-inputs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("pm.npz");
    let (ok, _, err) =
        qphil(&["collect", "pointmaze-umaze", "--style", "diverse", "--episodes", "20", "--out", s(&data)]);
    assert!(ok, "{err}");
    let norm_of = |kind: &str, standardize: bool| {
        let (run, cfg) = (dir.join(format!("{kind}-{standardize}")), dir.join(format!("{kind}-{standardize}.toml")));
        let text = match kind {
            "hiql" => format!("steps = 20\nvalue_hidden = [16]\nactor_hidden = [16]\nstandardize = {standardize}\n"),
            "qphil" => format!(
                "[tokenizer.vq]\ncodes = 4\nsteps = 20\n[planner]\nsteps = 5\n[landmark_policy]\nsteps = 20\nhidden = [16]\n\
                 standardize = {standardize}\n[goal_policy.iql]\nsteps = 20\nhidden = [16]\nstandardize = {standardize}\n"
            ),
            _ => format!("steps = 20\nhidden = [16]\nstandardize = {standardize}\n"),
        };
        std::fs::write(&cfg, text).unwrap();
        let (ok, out, err) = qphil(&["train", kind, "--dataset", s(&data), "--out", s(&run), "--config", s(&cfg)]);
        assert!(ok, "{out}{err}");
        let (ok, _, err) = qphil(&[
            "eval",
            "--checkpoint",
            s(&run),
            "--env",
            "pointmaze-umaze",
            "--pairs",
            "4",
            "--out",
            s(&dir.join("r.json")),
        ]);
        assert!(ok, "{err}");
        let bytes = |f: &str| std::fs::read(run.join(f)).unwrap();
        match kind {
            "hiql" => learner::agents::hiql::Hiql::from_bytes(&bytes("policy.safetensors")).unwrap().norm,
            "qphil" => {
                let policy = |name: &str| {
                    learner::iql::GoalPolicy::from_bytes(&bytes(&format!("{name}.safetensors")), name).unwrap().norm
                };
                let norm = policy("goal_policy");
                assert_eq!(policy("landmark_policy"), norm, "both policies alike");
                norm
            }
            _ => learner::agents::gcbc::Gcbc::from_bytes(&bytes("actor.safetensors")).unwrap().norm,
        }
    };
    for kind in ["gcbc", "hiql", "qphil"] {
        let raw = norm_of(kind, false);
        assert!(raw.mean.iter().all(|&m| m == 0.0) && raw.std.iter().all(|&v| v == 1.0), "{kind}: {raw:?}");
        let standardised = norm_of(kind, true);
        assert!(standardised.mean.iter().any(|&m| m != 0.0), "{kind}: {standardised:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
