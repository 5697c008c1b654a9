//! The iceoryx2 runtime end to end through the `qphil` binary: worker processes give the
//! same per-task results as the in-process path, a worker killed mid-run (or stopped) is
//! replaced and every task still finishes exactly once, a killed learner takes its workers
//! down and leaves no shared-memory files, SIGINT writes partial results that `--resume`
//! completes. Each test runs in its own iceoryx2 domain (QPHIL_IPC_DOMAIN), so parallel tests
//! never meet and each can count its own files.

mod common;
use common::run::*;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn workers_give_the_in_process_results_task_for_task() {
    let d = domain("lockstep");
    let dir = temp_dir("lockstep");
    for (env, pairs) in [("pointmaze-medium", "150"), ("antmaze-umaze", "6")] {
        let local = dir.join(format!("{env}-local.json"));
        run_ok(
            &d,
            &[
                "eval",
                "--policy",
                "expert",
                "--env",
                env,
                "--pairs",
                pairs,
                "--jobs",
                "2",
                "--envs-per-worker",
                "5",
                "--out",
                local.to_str().unwrap(),
            ],
        );
        for (w, m) in [("1", "4"), ("2", "3")] {
            let path = dir.join(format!("{env}-w{w}.json"));
            run_ok(
                &d,
                &[
                    "eval",
                    "--policy",
                    "expert",
                    "--env",
                    env,
                    "--pairs",
                    pairs,
                    "--workers",
                    w,
                    "--envs-per-worker",
                    m,
                    "--out",
                    path.to_str().unwrap(),
                ],
            );
            let (a, b) = (report(&local), report(&path));
            assert_eq!(episodes(&a).len(), pairs.parse::<usize>().unwrap());
            assert_eq!(episodes(&a), episodes(&b), "{env}: {w} workers x {m} envs differ from the in-process run");
            assert_eq!(a["success_rate"], b["success_rate"]);
            assert_eq!(b["worker_restarts"], 0);
            assert!(b["execution"].as_str().unwrap().contains("worker processes"));
        }
    }
    assert!(domain_files(&d).is_empty(), "left behind: {:?}", domain_files(&d));
    forget_domain(&d);
}

#[test]
fn a_killed_worker_is_replaced_and_every_task_runs_once() {
    let d = domain("kill");
    let dir = temp_dir("kill");
    let out = dir.join("killed.json");
    // 48 ant tasks on one worker take several seconds, so the kill at 0.7 s lands mid-run.
    let args = ["eval", "--policy", "expert", "--env", "antmaze-umaze", "--pairs", "48", "--envs-per-worker", "4"];
    let child = qphil(&d, &args)
        .args(["--workers", "1", "--out", out.to_str().unwrap()])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let workers = wait_for_children(&child, 1);
    std::thread::sleep(Duration::from_millis(700));
    common::signal(workers[0], 9);
    let output = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{err}");
    assert!(err.contains("died") && err.contains("re-queued"), "the death is reported: {err}");
    let killed = report(&out);
    assert_eq!(killed["worker_restarts"], 1, "the worker was killed mid-run (and the run outlived it)");
    let ids: Vec<u64> = episodes(&killed).iter().map(|e| e["task_id"].as_u64().unwrap()).collect();
    assert_eq!(ids, (0..48).collect::<Vec<u64>>(), "every task exactly once");

    let local = dir.join("local.json");
    run_ok(&d, &[&args[..], &["--out", local.to_str().unwrap()]].concat());
    assert_eq!(episodes(&killed), episodes(&report(&local)), "the crash changes no result");
    assert!(domain_files(&d).is_empty(), "left behind: {:?}", domain_files(&d));
    forget_domain(&d);
}

#[test]
fn a_stuck_worker_is_treated_as_dead() {
    let d = domain("stuck");
    let out = temp_dir("stuck").join("stuck.json");
    let mut child = qphil(
        &d,
        &[
            "eval",
            "--policy",
            "expert",
            "--env",
            "antmaze-umaze",
            "--pairs",
            "160",
            "--workers",
            "1",
            "--envs-per-worker",
            "4",
            "--worker-timeout",
            "0.5",
            "--out",
            out.to_str().unwrap(),
        ],
    )
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let workers = wait_for_children(&child, 1);
    std::thread::sleep(Duration::from_millis(300));
    // The run must still be going (160 ant tasks: seconds on any machine; 8 once ended first).
    assert!(child.try_wait().unwrap().is_none(), "the run ended before its worker was stopped");
    // SIGSTOP: alive, but silent.
    common::signal(workers[0], 19);
    let output = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{err}");
    assert!(err.contains("did not answer within 0.5s"), "{err}");
    let r = report(&out);
    assert_eq!(r["worker_restarts"], 1);
    assert_eq!(episodes(&r).len(), 160);
    assert!(!alive(workers[0]), "the stuck worker was killed");
    assert!(domain_files(&d).is_empty(), "left behind: {:?}", domain_files(&d));
    forget_domain(&d);
}

#[test]
fn a_killed_learner_takes_its_workers_down_and_leaves_no_files() {
    let d = domain("learner");
    let out = temp_dir("learner").join("never.json");
    let mut child = qphil(
        &d,
        &[
            "eval",
            "--policy",
            "expert",
            "--env",
            "antmaze-umaze",
            "--pairs",
            "256",
            "--workers",
            "2",
            "--envs-per-worker",
            "4",
            "--out",
            out.to_str().unwrap(),
        ],
    )
    .stderr(Stdio::null())
    .spawn()
    .unwrap();
    let workers = wait_for_children(&child, 2);
    std::thread::sleep(Duration::from_millis(500));
    assert!(!domain_files(&d).is_empty(), "the run's files exist while it runs");
    child.kill().unwrap();
    let t0 = Instant::now();
    child.wait().unwrap();
    while workers.iter().any(|&w| alive(w)) {
        assert!(t0.elapsed() < Duration::from_secs(1), "workers outlived their learner by a second");
        std::thread::sleep(Duration::from_millis(5));
    }
    // The workers ran iceoryx2's dead-node cleanup on their way out.
    wait_until(Duration::from_secs(2), || domain_files(&d).is_empty());
    assert!(domain_files(&d).is_empty(), "left behind: {:?}", domain_files(&d));
    // What a killed run leaves is its last partial report, whole (`--resume` finishes it).
    if out.exists() {
        let partial = report(&out);
        assert_eq!(partial["complete"], false);
        assert!(episodes(&partial).len() < 256);
    }
    forget_domain(&d);
}

#[test]
fn sigint_writes_partial_results_and_resume_finishes_them() {
    let d = domain("resume");
    let dir = temp_dir("resume");
    let out = dir.join("resumed.json");
    let args = ["eval", "--policy", "expert", "--env", "pointmaze-medium", "--pairs", "4000", "--envs-per-worker", "2"];
    let child = qphil(&d, &args)
        .args(["--workers", "1", "--out", out.to_str().unwrap()])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_children(&child, 1);
    std::thread::sleep(Duration::from_millis(800));
    common::signal(child.id(), 2);
    let output = child.wait_with_output().unwrap();
    assert_eq!(output.status.code(), Some(130), "{}", String::from_utf8_lossy(&output.stderr));
    let partial = report(&out);
    let n = episodes(&partial).len();
    assert_eq!(partial["complete"], false);
    assert!(n > 0 && n < 4000, "{n} episodes before the interrupt");

    run_ok(&d, &[&args[..], &["--workers", "1", "--resume", "--out", out.to_str().unwrap()]].concat());
    let resumed = report(&out);
    assert_eq!(resumed["complete"], true);
    let local = dir.join("local.json");
    run_ok(&d, &[&args[..], &["--out", local.to_str().unwrap()]].concat());
    assert_eq!(episodes(&resumed), episodes(&report(&local)), "resumed = uninterrupted, task for task");

    // A results file of another run is not resumed.
    let out2 = qphil(
        &d,
        &[
            "eval",
            "--policy",
            "expert",
            "--env",
            "pointmaze-large",
            "--pairs",
            "4000",
            "--resume",
            "--out",
            out.to_str().unwrap(),
        ],
    )
    .output()
    .unwrap();
    assert!(!out2.status.success());
    assert!(
        String::from_utf8_lossy(&out2.stderr).contains("cannot resume"),
        "{}",
        String::from_utf8_lossy(&out2.stderr)
    );
    assert!(domain_files(&d).is_empty(), "left behind: {:?}", domain_files(&d));
    forget_domain(&d);
}

#[test]
fn bad_worker_settings_fail_clearly() {
    let d = domain("bad");
    let out = temp_dir("bad").join("x.json");
    let o = qphil(
        &d,
        &[
            "eval",
            "--policy",
            "expert",
            "--env",
            "pointmaze-medium",
            "--pairs",
            "3",
            "--workers",
            "1",
            "--envs-per-worker",
            "0",
            "--out",
            out.to_str().unwrap(),
        ],
    )
    .output()
    .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--envs-per-worker must be at least 1"));
    // A worker started by hand without the runtime's arguments, or with a bad env, says
    // what is wrong.
    let worker = |args: &[&str]| {
        let o = qphil(&d, &[&["sim-worker"], args].concat()).output().unwrap();
        (o.status.code(), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let (code, err) = worker(&["--env", "pointmaze-medium"]);
    assert_eq!(code, Some(2));
    assert!(err.contains("missing --run"), "{err}");
    let runtime =
        ["--run", "abc", "--worker", "0", "--generation", "1", "--envs", "2", "--learner-pid", "0", "--spin-us", "0"];
    let (code, err) = worker(&[&runtime[..], &["--env", "pointmaze-nowhere"]].concat());
    assert_eq!(code, Some(2));
    assert!(err.contains("unknown maze `nowhere`"), "{err}");
    let (code, err) = worker(&[&runtime[..], &["--env", "antmaze-medium", "--physics", "fast"]].concat());
    assert_eq!(code, Some(2));
    assert!(err.contains("unknown physics `fast`"), "{err}");
    let (_, err) = worker(&["--run", "a/b"]);
    assert!(err.contains("bad run id"), "{err}");
    forget_domain(&d);
}

#[test]
fn bench_ipc_runs_both_transports_and_checks_the_echo() {
    let d = domain("bench");
    let out = qphil(&d, &["bench", "ipc", "--envs", "3", "--round-trips", "60", "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let r = &v.as_array().unwrap()[0];
    assert_eq!(r["envs"], 3);
    for row in ["iceoryx2_blocking", "iceoryx2_spin", "unix_socket"] {
        assert_eq!(r[row]["round_trips"], 60, "{row}");
        let (p50, p99) = (r[row]["p50_us"].as_f64().unwrap(), r[row]["p99_us"].as_f64().unwrap());
        assert!(p50 > 0.0 && p99 >= p50, "{row}: p50 {p50}, p99 {p99}");
    }
    assert!(domain_files(&d).is_empty(), "left behind: {:?}", domain_files(&d));
    // Pinned: both ends on CPU 0; the report says so. A one-CPU --pin is refused.
    let out =
        qphil(&d, &["bench", "ipc", "--envs", "1", "--round-trips", "20", "--pin", "0,0", "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v[0]["pinned"], serde_json::json!([0, 0]));
    let out = qphil(&d, &["bench", "ipc", "--envs", "1", "--pin", "0"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--pin takes two CPUs"));
    forget_domain(&d);
}

#[test]
fn lockstep_workers_step_like_a_batch_in_process_and_name_a_dead_one() {
    use ipc_schemas::{command, EnvCommand, EnvStatus};
    use runtime::{Lockstep, LockstepConfig, WorkerCommand};
    use sim_workers::{sample_tasks, EnvBatch, EnvSpec, TaskSet};
    use std::sync::Arc;

    let d = domain("lockstep");
    // The only test of this binary that makes iceoryx2 nodes in its own process.
    std::env::set_var("QPHIL_IPC_DOMAIN", &d);
    let spec = Arc::new(EnvSpec::parse("antmaze-umaze", None, None).unwrap());
    let (w, m, od, ad) = (2, 3, spec.obs_dim(), spec.act_dim());
    let n = w * m;
    let config = LockstepConfig {
        workers: w,
        envs_per_worker: m,
        obs_dim: od,
        act_dim: ad,
        reply_timeout: Duration::from_secs(10),
        spin: Duration::ZERO,
    };
    let args = ["sim-worker", "--env", "antmaze-umaze"].map(String::from).to_vec();
    let worker = WorkerCommand { program: PathBuf::from(env!("CARGO_BIN_EXE_qphil")), args };
    let mut remote = Lockstep::start(&config, &worker).unwrap();
    let mut local = EnvBatch::new(spec.clone(), n);
    let tasks = sample_tasks(&spec.maze, TaskSet::Random { count: n }, 1).unwrap();
    let mut commands: Vec<EnvCommand> =
        tasks.iter().map(|&task| EnvCommand { kind: command::START, task, ..Default::default() }).collect();
    let (mut obs_l, mut obs_r) = (vec![0.0f32; n * od], vec![1.0f32; n * od]);
    let (mut st_l, mut st_r) = (vec![EnvStatus::default(); n], vec![EnvStatus::default(); n]);
    for step in 0..60 {
        let actions: Vec<f32> = (0..n * ad).map(|k| ((step * 31 + k) as f32 * 0.37).sin()).collect();
        local.apply(&commands, &actions, &mut obs_l, &mut st_l).unwrap();
        remote.step(&commands, &actions, &mut st_r, &mut obs_r).unwrap();
        assert_eq!(st_l, st_r, "step {step}");
        assert_eq!(
            obs_l.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            obs_r.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        commands.iter_mut().for_each(|c| c.kind = command::STEP);
    }
    assert!(st_r.iter().all(|s| s.steps == 59 && s.is_active()), "{st_r:?}");
    // Bad buffers are refused before anything is sent.
    let err = remote.step(&commands[..1], &[], &mut st_r, &mut obs_r).unwrap_err().to_string();
    assert!(err.contains("takes 6 commands"), "{err}");
    // A dead worker is named.
    let pids = remote.pids();
    assert!(Command::new("kill").args(["-9", &pids[1].to_string()]).status().unwrap().success());
    let actions = vec![0.0f32; n * ad];
    let err = remote.step(&commands, &actions, &mut st_r, &mut obs_r).unwrap_err().to_string();
    assert!(err.contains("worker 1") && err.contains("died"), "{err}");
    drop(remote);
    wait_until(Duration::from_secs(5), || domain_files(&d).is_empty());
    assert!(!alive(pids[0]), "worker 0 outlived its batch");
    assert_eq!(domain_files(&d), Vec::<PathBuf>::new());
    forget_domain(&d);
}

#[test]
fn sigkill_loses_at_most_the_last_percent_and_resume_finishes() {
    let d = domain("sigkill");
    let dir = temp_dir("sigkill");
    let out = dir.join("killed.json");
    // The ant, so that episodes are in flight whenever the kill lands.
    let args = ["eval", "--policy", "expert", "--env", "antmaze-umaze", "--pairs", "120", "--envs-per-worker", "4"];
    let mut child = qphil(&d, &args)
        .args(["--workers", "2", "--out", out.to_str().unwrap()])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // The partial report appears after the first 1% (2 tasks); kill once it holds a few.
    let t0 = Instant::now();
    let before = loop {
        if let Ok(text) = std::fs::read_to_string(&out) {
            let v: serde_json::Value = serde_json::from_str(&text).expect("the partial file is whole JSON");
            if episodes(&v).len() >= 6 {
                break v;
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "no partial results written");
        std::thread::sleep(Duration::from_millis(20));
    };
    common::signal(child.id(), 9);
    child.wait().unwrap();
    assert_eq!(before["complete"], false);
    let partial = report(&out);
    assert_eq!(partial["complete"], false);
    let n = episodes(&partial).len();
    assert!((6..120).contains(&n), "{n} episodes in the partial file");
    // No temporary file is left under another name in the folder but the results file.
    let names: Vec<String> =
        std::fs::read_dir(&dir).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    assert!(names.iter().all(|n| n == "killed.json" || n.starts_with('.')), "{names:?}");

    run_ok(&d, &[&args[..], &["--workers", "2", "--resume", "--out", out.to_str().unwrap()]].concat());
    let resumed = report(&out);
    assert_eq!(resumed["complete"], true);
    let whole = dir.join("whole.json");
    run_ok(&d, &[&args[..], &["--out", whole.to_str().unwrap()]].concat());
    assert_eq!(episodes(&resumed), episodes(&report(&whole)), "resumed = uninterrupted, task for task");
    // The killed learner's workers follow it; the shared memory goes with them.
    wait_until(Duration::from_secs(10), || domain_files(&d).is_empty());
    assert!(domain_files(&d).is_empty(), "left behind: {:?}", domain_files(&d));
    forget_domain(&d);
}

/// The shared memory's threat model (ARCHITECTURE.md): another local user can neither read
/// nor write a run's shared memory or iceoryx2's files. The tests run as root, so the other
/// user is `nobody` (uid 65534) through `setpriv`. The one file open to everyone is the
/// domain's 16-byte node counter, which iceoryx2 creates world-writable on purpose (node ids
/// of all users' processes come from it); it carries no data of a run.
#[test]
fn another_user_cannot_open_a_runs_shared_memory() {
    let uid = Command::new("id").arg("-u").output().unwrap();
    if String::from_utf8_lossy(&uid.stdout).trim() != "0" {
        eprintln!("skipped: acting as another user needs root");
        return;
    }
    let d = domain("perm");
    let out = temp_dir("perm").join("never.json");
    let mut child =
        qphil(&d, &["eval", "--policy", "expert", "--env", "antmaze-medium", "--pairs", "200", "--workers", "2"])
            .args(["--out", out.to_str().unwrap()])
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
    wait_for_children(&child, 2);
    std::thread::sleep(Duration::from_millis(800));
    let files = domain_files(&d);
    assert!(files.len() >= 10, "the run's files exist while it runs: {files:?}");
    let as_nobody = |script: &str, path: &std::path::Path| {
        let o = Command::new("setpriv")
            .args(["--reuid=65534", "--regid=65534", "--clear-groups", "sh", "-c", script, "sh"])
            .arg(path)
            .output()
            .unwrap();
        String::from_utf8_lossy(&o.stdout).trim().to_string()
    };
    let probe = r#"test -r "$1" && echo read; test -w "$1" && echo write; true"#;
    let mut open: Vec<String> = Vec::new();
    for f in files.iter().chain(counter_files(&d).iter()) {
        let got = as_nobody(probe, f);
        if !got.is_empty() {
            open.push(format!("{}: {}", f.display(), got.replace('\n', "+")));
        }
    }
    // iceoryx2's folder (node and service records, event sockets) is closed as a whole.
    let folder = std::env::temp_dir().join("iceoryx2");
    assert_eq!(as_nobody(r#"ls "$1" >/dev/null 2>&1 && echo listed; true"#, &folder), "");
    child.kill().unwrap();
    child.wait().unwrap();
    let counters = counter_files(&d);
    assert_eq!(counters.len(), 1, "one node counter: {counters:?}");
    assert_eq!(open, vec![format!("{}: read+write", counters[0].display())], "files another user can open");
    wait_until(Duration::from_secs(2), || domain_files(&d).is_empty());
    forget_domain(&d);
}
