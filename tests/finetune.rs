//! `qphil finetune` end to end at CI size: a short offline QPHIL run on pointmaze-medium,
//! then online fine-tuning through one simulator worker process. The fixed schedule
//! (`--sync`) gives the same bytes when resumed, when a worker is killed mid-round (its
//! partial episodes are dropped, never half-appended) and for any worker count, envs per
//! worker or the in-process path; success on the 200 evaluation pairs
//! ends at least at the offline score minus 5 points; the default mode (training thread,
//! policy snapshots) runs, stops on SIGINT with a checkpoint and resumes; the fine-tuned
//! folder is a QPHIL run folder `qphil eval` reads; a planner retrained online resumes to
//! the same bytes.

mod common;
use common::children;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use qphil_data::dataset::Dataset;

fn qphil(domain: &str) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_qphil"));
    c.env("QPHIL_IPC_DOMAIN", domain);
    c
}

fn run_ok(domain: &str, args: &[&str]) -> String {
    let out = qphil(domain).args(args).output().unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "qphil {args:?} failed:\n{stdout}\n{stderr}");
    format!("{stdout}{stderr}")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The offline run all tests fine-tune from (trained once per test binary).
fn offline() -> &'static (PathBuf, PathBuf) {
    static RUN: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("qphil-finetune-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let data = dir.join("pm.npz");
        let args = ["collect", "pointmaze-medium", "--style", "diverse", "--episodes", "300", "--seed", "0"];
        run_ok("ftcollect", &[&args[..], &["--out", s(&data)]].concat());
        let agent = dir.join("offline");
        let config = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/qphil-finetune.toml");
        run_ok("fttrain", &["train", "qphil", "--dataset", s(&data), "--out", s(&agent), "--config", config]);
        (data, agent)
    })
}

fn settings(dir: &Path, text: &str) -> PathBuf {
    let p = dir.join("finetune.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn fresh(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qphil-finetune-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The fixed-schedule run's arguments (evaluating at every round's end, so that a run
/// stopped at any round meets the same evaluations as one that is not).
fn sync_args<'a>(out: &'a Path, config: &'a Path, steps: &'a str) -> Vec<&'a str> {
    let (data, agent) = offline();
    vec![
        "finetune",
        "--checkpoint",
        s(agent),
        "--dataset",
        s(data),
        "--env",
        "pointmaze-medium",
        "--out",
        s(out),
        "--config",
        s(config),
        "--online-steps",
        steps,
        "--workers",
        "1",
        "--envs-per-worker",
        "8",
        "--sync",
    ]
}

const SYNC: &str = "eval_every = 1\neval_pairs = 200\nround_episodes = 16\n";
const FILES: [&str; 4] =
    ["landmark_policy.safetensors", "goal_policy.safetensors", "replay.npz", "finetune_state.safetensors"];

fn same_files(a: &Path, b: &Path) {
    for f in FILES {
        assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(), "{f} differs");
    }
}

/// The `finetune` rows of metrics.csv: (env steps, metric, value).
fn curve(dir: &Path) -> Vec<(u64, String, f64)> {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .filter_map(|l| l.strip_prefix("finetune,"))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0].parse().unwrap(), f[1].to_string(), f[2].parse().unwrap())
        })
        .collect()
}

/// The number before `what` in `text` ("12 updates" -> 12).
fn count_before(text: &str, what: &str) -> u64 {
    let at = text.find(what).unwrap_or_else(|| panic!("no `{what}` in {text}"));
    text[..at].split_whitespace().last().unwrap().trim_start_matches('(').parse().unwrap()
}

#[test]
fn sync_finetuning_keeps_its_score_and_resumes_bit_for_bit() {
    let dir = fresh("sync");
    let config = settings(&dir, SYNC);
    let whole = dir.join("whole");
    let out = run_ok("ftsync", &sync_args(&whole, &config, "30000"));
    // The replay: every training episode whole, its rows the env steps plus one per episode.
    let env_steps = count_before(&out, "env steps");
    let episodes = count_before(&out, "episodes in the replay");
    let replay = Dataset::read(&whole.join("replay.npz")).unwrap();
    assert_eq!(replay.episodes().len() as u64, episodes);
    assert_eq!(replay.len() as u64, env_steps + episodes, "{out}");
    assert!(env_steps >= 30000 && episodes.is_multiple_of(16), "{out}");
    // One snapshot after each round's updates.
    assert_eq!(count_before(&out, "policy snapshots"), episodes / 16, "{out}");
    // The curve: the offline score at 0 steps on the same pairs, one point per round.
    let success: Vec<(u64, f64)> =
        curve(&whole).into_iter().filter(|r| r.1 == "eval/success").map(|r| (r.0, r.2)).collect();
    assert_eq!(success.len() as u64, episodes / 16 + 1, "{success:?}");
    let (first, last) = (success[0], success[success.len() - 1]);
    assert_eq!((first.0, last.0), (0, env_steps));
    eprintln!("success on 200 pairs: {success:?}");
    assert!(last.1 >= first.1 - 0.05, "fine-tuning lost more than 5 points: {success:?}");
    assert!(curve(&whole).iter().any(|r| r.1 == "goal/value/loss" && r.2.is_finite()));
    assert!(std::fs::read(whole.join("curve.png")).unwrap().starts_with(b"\x89PNG"));
    // The TensorBoard copy of metrics.csv carries the curve's tag (python/tests reads such
    // files back with TensorBoard itself).
    let events = std::fs::read(whole.join(qphil_data::tensorboard::EVENTS_FILE)).unwrap();
    // The tag, then the simple_value field's key (field 2, fixed 32 bits).
    let needle = b"finetune/eval/success\x15";
    assert!(events.windows(needle.len()).any(|w| w == needle), "no eval/success scalar in the event file");
    // The folder is a QPHIL run folder: `qphil eval` with the seed the last evaluation
    // records runs the same 200 episodes.
    let read = |p: &Path| -> serde_json::Value { serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap() };
    let last = read(&whole.join("results.json"));
    let seed = last["seed"].to_string();
    let results = dir.join("results.json");
    let eval = ["eval", "--checkpoint", s(&whole), "--env", "pointmaze-medium", "--pairs", "200", "--seed", &seed];
    run_ok("ftsync", &[&eval[..], &["--out", s(&results)]].concat());
    let again = read(&results);
    assert_eq!(again["success_rate"], last["success_rate"]);
    let episode = |e: &serde_json::Value| (e["task_id"].clone(), e["success"].clone(), e["steps"].clone());
    let episodes = |r: &serde_json::Value| r["episodes"].as_array().unwrap().iter().map(episode).collect::<Vec<_>>();
    assert_eq!(episodes(&again), episodes(&last));

    // Stopped part-way and resumed: the same bytes.
    let parts = dir.join("parts");
    run_ok("ftsync", &sync_args(&parts, &config, "12000"));
    let err = qphil("ftsync").args(sync_args(&parts, &config, "30000")).output().unwrap();
    assert!(!err.status.success() && String::from_utf8_lossy(&err.stderr).contains("--resume"));
    run_ok("ftsync", &[&sync_args(&parts, &config, "30000")[..], &["--resume"]].concat());
    same_files(&whole, &parts);

    // A truncated training state is refused by name.
    let state = parts.join("finetune_state.safetensors");
    let bytes = std::fs::read(&state).unwrap();
    std::fs::write(&state, &bytes[..bytes.len() / 2]).unwrap();
    let bad = qphil("ftsync").args(sync_args(&parts, &config, "40000")).arg("--resume").output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("finetune_state.safetensors"), "{err}");

    // Another seed gives other bytes (the check above can fail).
    let other = dir.join("other");
    run_ok("ftsync", &[&sync_args(&other, &config, "3000")[..], &["--seed", "1"]].concat());
    assert!(std::fs::read(other.join("replay.npz")).unwrap() != std::fs::read(parts.join("replay.npz")).unwrap());
}

/// The planner retrained online (`planner_every`): it changes at its schedule, the
/// folder's `planner.safetensors` is the retrained one, the curve logs its retrainings, and
/// a run stopped between retrainings resumes to the same bytes.
#[test]
fn the_planner_retrains_online_and_resumes_bit_for_bit() {
    let dir = fresh("planner");
    // Every round (16 episodes, some thousand steps) passes a multiple of 1,000 env steps:
    // one retraining per round, those it passed more are not made up.
    let config = settings(&dir, &format!("{SYNC}planner_every = 1000\nplanner_steps = 20\n"));
    let whole = dir.join("whole");
    run_ok("ftplan", &sync_args(&whole, &config, "12000"));
    let planner = |d: &Path| std::fs::read(d.join("planner.safetensors")).unwrap();
    assert!(planner(&whole) != planner(&offline().1), "the planner was not retrained");
    let rows = curve(&whole);
    let rounds = rows.iter().filter(|r| r.1 == "eval/success").count() - 1;
    let retrains: Vec<f64> = rows.iter().filter(|r| r.1 == "planner/retrains").map(|r| r.2).collect();
    assert!(rounds >= 2, "{rows:?}");
    assert_eq!(retrains, (1..=rounds).map(|k| k as f64).collect::<Vec<_>>());
    assert!(curve(&whole).iter().any(|r| r.1 == "planner/online_sequences" && r.2 > 0.0));
    let parts = dir.join("parts");
    run_ok("ftplan", &sync_args(&parts, &config, "6000"));
    run_ok("ftplan", &[&sync_args(&parts, &config, "12000")[..], &["--resume"]].concat());
    same_files(&whole, &parts);
    assert!(planner(&whole) == planner(&parts), "planner.safetensors differs");
}

#[test]
fn a_worker_killed_mid_round_changes_no_byte() {
    let dir = fresh("kill");
    let config = settings(&dir, SYNC);
    let (whole, killed) = (dir.join("whole"), dir.join("killed"));
    run_ok("ftkill", &sync_args(&whole, &config, "12000"));
    let child = qphil("ftkill")
        .args(sync_args(&killed, &config, "12000"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Workers live only during a round: the first is the evaluation at 0 steps, the second
    // the first training round's. Kill that one 20 ms into its round.
    let (mut seen, t0) = (Vec::new(), Instant::now());
    while seen.len() < 2 && t0.elapsed() < Duration::from_secs(120) {
        for p in children(child.id()) {
            if !seen.contains(&p) {
                seen.push(p);
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(seen.len(), 2, "no second worker appeared");
    std::thread::sleep(Duration::from_millis(20));
    common::signal(seen[1], 9);
    let output = child.wait_with_output().unwrap();
    let out = format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    assert!(output.status.success(), "{out}");
    assert_eq!(count_before(&out, "worker restarts"), 1, "{out}");
    same_files(&whole, &killed);

    // Nor do the worker count, the envs per worker or running in this process: rounds are
    // task lists, their episodes depend on their tasks alone, and --sync appends them in
    // task order.
    for (workers, envs) in [("2", "4"), ("0", "4")] {
        let other = dir.join(format!("w{workers}"));
        let mut args = sync_args(&other, &config, "12000");
        let w = args.iter().position(|a| *a == "--workers").unwrap();
        (args[w + 1], args[w + 3]) = (workers, envs);
        run_ok("ftkill", &args);
        same_files(&whole, &other);
    }
}

#[test]
fn default_mode_trains_beside_the_rollouts_and_resumes_after_sigint() {
    let dir = fresh("async");
    let config = settings(&dir, "eval_every = 5000\neval_pairs = 50\nround_episodes = 16\nsnapshot_every = 20\n");
    let out = dir.join("run");
    let (data, agent) = offline();
    let args = [
        "finetune",
        "--checkpoint",
        s(agent),
        "--dataset",
        s(data),
        "--env",
        "pointmaze-medium",
        "--out",
        s(&out),
        "--config",
        s(&config),
        "--workers",
        "1",
        "--envs-per-worker",
        "8",
    ];
    let child = qphil("ftasync")
        .args(args)
        .args(["--online-steps", "1000000"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // SIGINT once the first training round has run (the curve has its second point).
    let t0 = Instant::now();
    while curve_points(&out) < 2 && t0.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(20));
    }
    common::signal(child.id(), 2);
    let output = child.wait_with_output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    assert_eq!(output.status.code(), Some(130), "{text}");
    assert!(text.contains("interrupted: checkpoint written"), "{text}");
    let stopped_at = count_before(&text, "env steps (");
    let replay = Dataset::read(&out.join("replay.npz")).unwrap();
    assert!(replay.len() as u64 <= stopped_at + replay.episodes().len() as u64);
    assert!(count_before(&text, "policy snapshots") >= 2, "the training thread published snapshots: {text}");
    // Resumed, it goes on from there to the end.
    let steps = (stopped_at + 6000).to_string();
    let resumed = run_ok("ftasync", &[&args[..], &["--online-steps", &steps, "--resume"]].concat());
    assert!(count_before(&resumed, "env steps (") >= stopped_at + 6000, "{resumed}");
    let replay2 = Dataset::read(&out.join("replay.npz")).unwrap();
    assert_eq!(&replay2.observations[..replay.observations.len()], &replay.observations[..], "the replay grew on");
    assert!(replay2.len() > replay.len());
}

fn curve_points(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .map(|t| t.lines().filter(|l| l.starts_with("finetune,") && l.contains(",eval/success,")).count())
        .unwrap_or(0)
}

#[test]
fn bad_requests_are_refused_before_anything_is_written() {
    let dir = fresh("refuse");
    let config = settings(&dir, SYNC);
    let out = dir.join("never");
    let mut args = sync_args(&out, &config, "1000");
    let env = args.iter().position(|a| *a == "pointmaze-medium").unwrap();
    args[env] = "antmaze-medium";
    let bad = qphil("ftrefuse").args(&args).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("4-d states and 2-d actions; antmaze-medium has 29 and 8"), "{err}");
    assert!(!out.exists(), "nothing written");
    let bad = qphil("ftrefuse").args(sync_args(&out, &config, "1000")).arg("--resume").output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("holds no fine-tuning state"), "{err}");
    let bad = qphil("ftrefuse").args(sync_args(&out, &config, "1000")).args(["--approach-step=-1"]).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("approach_step) is -1"), "{err}");
    assert!(!out.exists(), "nothing written");
    let bad_config = settings(&dir, "online_ratio = 2.0\n");
    let bad = qphil("ftrefuse").args(sync_args(&out, &bad_config, "1000")).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("online_ratio 2"), "{err}");
}

#[test]
fn the_finetuned_folder_acts_as_the_run_did() {
    let dir = fresh("overrides");
    let config = settings(&dir, SYNC);
    let out = dir.join("reach");
    run_ok(
        "ftoverrides",
        &[&sync_args(&out, &config, "3000")[..], &["--approach-step", "3", "--replan", "1"]].concat(),
    );
    let saved = std::fs::read_to_string(out.join("config.toml")).unwrap();
    let agent = learner::agents::qphil::QphilConfig::from_toml(&saved).unwrap().agent;
    assert_eq!((agent.approach_step, agent.replan), (3.0, learner::navigation::Replan::One), "{saved}");
    // The run's last evaluation and `qphil eval` of the folder, with no flags, agree.
    let read = |p: &Path| -> serde_json::Value { serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap() };
    let last = read(&out.join("results.json"));
    let policy = last["policy"].as_str().unwrap().to_string();
    assert!(policy.contains("replan 1") && policy.contains("goal policy reach 3 m"), "{policy}");
    let results = dir.join("results.json");
    let seed = last["seed"].to_string();
    let eval = ["eval", "--checkpoint", s(&out), "--env", "pointmaze-medium", "--pairs", "200", "--seed", &seed];
    run_ok("ftoverrides", &[&eval[..], &["--out", s(&results)]].concat());
    let again = read(&results);
    assert_eq!((&again["success_rate"], &again["policy"]), (&last["success_rate"], &last["policy"]));
}
