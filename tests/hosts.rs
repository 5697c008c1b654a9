//! Evaluation across hosts, on one machine as CI can: `qphil host` processes on localhost
//! (each in its own iceoryx2 domain, multicast scouting off, explicit endpoints) and a
//! `qphil eval --hosts` coordinator. Results must be those of `--workers 1` on one host,
//! task for task, for the expert and a QPHIL checkpoint, also when a host is SIGKILLed
//! mid-run; a host pinned to another checkpoint or env is refused with a clear error.
#![cfg(feature = "hosts")]

mod common;
use common::run::{domain, qphil, report, run_ok, temp_dir, wait_until};
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A `qphil host` process, killed when dropped.
struct Host {
    child: Child,
    endpoint: String,
    log: PathBuf,
}

impl Drop for Host {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A free TCP port on localhost (bound and released; the host binds it next).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Starts `qphil host` with `args` in its own domain and waits until it listens.
fn host(name: &str, args: &[&str]) -> Host {
    let dir = temp_dir("hosts");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let log = dir.join(format!("{name}.log"));
    let cache = dir.join(format!("{name}-cache"));
    let child = qphil(&domain(name), &[&["host", "--listen", &endpoint, "--cache", s(&cache)], args].concat())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let h = Host { child, endpoint, log };
    wait_until(Duration::from_secs(20), || std::fs::read_to_string(&h.log).unwrap_or_default().contains("qphil host"));
    assert!(std::fs::read_to_string(&h.log).unwrap().contains("qphil host"), "the host did not start");
    h
}

fn endpoints(hosts: &[&Host]) -> String {
    hosts.iter().map(|h| h.endpoint.as_str()).collect::<Vec<_>>().join(",")
}

/// A tiny QPHIL run folder on pointmaze-medium (trained once per test binary).
fn checkpoint() -> &'static PathBuf {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = temp_dir("hosts-agent");
        let data = dir.join("pm.npz");
        let collect = ["collect", "pointmaze-medium", "--style", "diverse", "--episodes", "60", "--seed", "0"];
        run_ok("hcollect", &[&collect[..], &["--out", s(&data)]].concat());
        let config = dir.join("tiny.toml");
        std::fs::write(
            &config,
            "[tokenizer.vq]\nsteps = 200\n[planner]\nsteps = 100\n[landmark_policy]\nsteps = 200\nhidden = [32, 32]\n\
             [goal_policy.iql]\nsteps = 200\nhidden = [32, 32]\n",
        )
        .unwrap();
        let agent = dir.join("agent");
        let _ = std::fs::remove_dir_all(&agent);
        run_ok("htrain", &["train", "qphil", "--dataset", s(&data), "--out", s(&agent), "--config", s(&config)]);
        agent
    })
}

/// `qphil eval` on one host with one worker process: the reference.
fn one_host(policy: &[&str], env: &str, pairs: &str, out: &Path) -> serde_json::Value {
    let args = [&["eval", "--env", env, "--pairs", pairs, "--workers", "1", "--out", s(out)], policy].concat();
    run_ok(&domain("href"), &args);
    report(out)
}

fn on_hosts(hosts: &[&Host], policy: &[&str], env: &str, pairs: &str, chunk: &str, out: &Path) -> serde_json::Value {
    let e = endpoints(hosts);
    let args =
        [&["eval", "--env", env, "--pairs", pairs, "--hosts", &e, "--chunk", chunk, "--out", s(out)], policy].concat();
    run_ok(&domain("hcoord"), &args);
    report(out)
}

#[test]
fn two_hosts_give_the_results_of_one_for_the_expert_and_an_agent() {
    let dir = temp_dir("hosts-same");
    // One host steps its envs in worker processes, the other in process: where a host runs
    // its episodes does not matter either.
    let a = host("hsa", &["--workers", "1", "--envs-per-worker", "8"]);
    let b = host("hsb", &["--jobs", "1", "--envs-per-worker", "4"]);
    let expert = ["--policy", "expert"];
    let want = one_host(&expert, "pointmaze-medium", "300", &dir.join("one.json"));
    let got = on_hosts(&[&a, &b], &expert, "pointmaze-medium", "300", "16", &dir.join("hosts.json"));
    assert_eq!(got["episodes"], want["episodes"]);
    assert_eq!(got["episodes"].as_array().unwrap().len(), 300);
    assert!(got["execution"].as_str().unwrap().starts_with("2 hosts, chunks of 16"), "{}", got["execution"]);
    assert_eq!((got["complete"].as_bool(), got.get("hosts_lost")), (Some(true), None));

    let ck = checkpoint();
    let agent = ["--checkpoint", s(ck)];
    let want = one_host(&agent, "pointmaze-medium", "120", &dir.join("one-agent.json"));
    let got = on_hosts(&[&a, &b], &agent, "pointmaze-medium", "120", "16", &dir.join("hosts-agent.json"));
    // The plans travel with the results, so the diagnostics agree too.
    for key in ["episodes", "policy", "diagnostics", "success_rate"] {
        assert_eq!(got[key], want[key], "{key}");
    }
    assert!(got["episodes"][0]["plan"].is_object(), "an agent's results carry its plans");
    // Each host received the checkpoint once, under its content hash.
    for h in [&a, &b] {
        let log = std::fs::read_to_string(&h.log).unwrap();
        assert!(!log.contains("refused"), "{log}");
    }
    let cached =
        |name: &str| std::fs::read_dir(temp_dir("hosts").join(format!("{name}-cache/checkpoints"))).unwrap().count();
    assert_eq!((cached("hsa"), cached("hsb")), (1, 1));
    // A second run finds it there (no second transfer) and gives the same results.
    let again = on_hosts(&[&a], &agent, "pointmaze-medium", "120", "64", &dir.join("again.json"));
    assert_eq!(again["episodes"], want["episodes"]);
}

#[test]
fn a_killed_host_has_its_chunks_rerun_on_the_other() {
    let dir = temp_dir("hosts-kill");
    let mut a = host("hka", &["--workers", "1", "--envs-per-worker", "4"]);
    let b = host("hkb", &["--workers", "1", "--envs-per-worker", "4"]);
    let expert = ["--policy", "expert"];
    let out = dir.join("hosts.json");
    let e = endpoints(&[&a, &b]);
    let args =
        ["eval", "--policy", "expert", "--env", "antmaze-umaze", "--pairs", "192", "--hosts", &e, "--chunk", "4"];
    let coordinator = qphil(&domain("hkcoord"), &[&args[..], &["--out", s(&out)]].concat())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Kill host A once the run has written its first partial results: mid-run.
    wait_until(Duration::from_secs(60), || {
        std::fs::read_to_string(&out).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok()).is_some()
    });
    let partial = report(&out);
    assert_eq!(partial["complete"], false, "the run ended before the host could be killed");
    a.child.kill().unwrap();
    a.child.wait().unwrap();
    let done = coordinator.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(done.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("host {} lost", a.endpoint)), "{stderr}");
    let got = report(&out);
    assert_eq!(got["hosts_lost"], 1);
    let want = one_host(&expert, "antmaze-umaze", "192", &dir.join("one.json"));
    let ids: Vec<u64> = got["episodes"].as_array().unwrap().iter().map(|e| e["task_id"].as_u64().unwrap()).collect();
    let mut unique = ids.clone();
    unique.dedup();
    assert_eq!((ids.len(), unique.len()), (192, 192), "every task once");
    assert_eq!(got["episodes"], want["episodes"]);
}

#[test]
fn a_host_pinned_to_another_checkpoint_or_env_is_refused() {
    let dir = temp_dir("hosts-refuse");
    let ck = checkpoint();
    // Another checkpoint: the same folder with one policy's weights changed.
    let other = dir.join("other");
    let _ = std::fs::remove_dir_all(&other);
    std::fs::create_dir_all(&other).unwrap();
    for f in std::fs::read_dir(ck).unwrap() {
        let f = f.unwrap();
        if f.path().is_file() {
            std::fs::copy(f.path(), other.join(f.file_name())).unwrap();
        }
    }
    let mut bytes = std::fs::read(other.join("goal_policy.safetensors")).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(other.join("goal_policy.safetensors"), bytes).unwrap();
    let pinned = host("hra", &["--checkpoint", s(&other)]);
    let large = host("hrb", &["--env", "antmaze-large"]);
    let refused = |h: &Host, policy: &[&str], env: &[&str]| {
        let r = dir.join("r.json");
        let args =
            [&["eval", "--pairs", "8", "--hosts", &h.endpoint, "--out", s(&r)], policy, &["--env"], env].concat();
        let out = qphil(&domain("hrcoord"), &args).output().unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let e = refused(&pinned, &["--checkpoint", s(ck)], &["pointmaze-medium"]);
    assert!(e.contains(&format!("the host at {} refused the run", pinned.endpoint)), "{e}");
    assert!(e.contains("serves only checkpoint") && e.contains("the run's checkpoint has hash"), "{e}");
    let e = refused(&large, &["--policy", "expert"], &["antmaze-medium"]);
    assert!(e.contains("serves only antmaze-large") && e.contains("the run is antmaze-medium"), "{e}");
    let e = refused(&large, &["--policy", "expert"], &["antmaze-large", "--physics", "gymnasium"]);
    assert!(
        e.contains("serves only antmaze-large") && e.contains("the run is antmaze-large (gymnasium physics)"),
        "{e}"
    );
    // Nothing was written for a refused run, and no endpoint without a host is taken for one.
    assert!(!dir.join("r.json").exists());
    let nobody = format!("tcp/127.0.0.1:{}", free_port());
    let out = qphil(&domain("hrcoord"), &["eval", "--policy", "expert", "--env", "pointmaze-medium", "--pairs", "8"])
        .args(["--hosts", &nobody, "--out", s(&dir.join("r.json"))])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && e.contains(&format!("cannot reach the host at {nobody}")), "{e}");
}

#[test]
fn ctrl_c_writes_what_is_done_and_resume_runs_the_rest_on_the_hosts() {
    let dir = temp_dir("hosts-resume");
    let a = host("hia", &["--workers", "1", "--envs-per-worker", "4"]);
    let b = host("hib", &["--jobs", "1", "--envs-per-worker", "4"]);
    let out = dir.join("hosts.json");
    let e = endpoints(&[&a, &b]);
    let args =
        ["eval", "--policy", "expert", "--env", "antmaze-umaze", "--pairs", "192", "--hosts", &e, "--chunk", "4"];
    let args = [&args[..], &["--out", s(&out)]].concat();
    let coordinator = qphil(&domain("hicoord"), &args).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    wait_until(Duration::from_secs(60), || {
        std::fs::read_to_string(&out).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok()).is_some()
    });
    common::signal(coordinator.id(), libc::SIGINT);
    let done = coordinator.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert_eq!(done.status.code(), Some(130), "{stderr}");
    let partial = report(&out);
    let n = partial["episodes"].as_array().unwrap().len();
    assert_eq!(partial["complete"], false);
    assert!(n > 0 && n < 192, "{n} episodes written at Ctrl-C");
    run_ok(&domain("hicoord"), &[&args[..], &["--resume"]].concat());
    let got = report(&out);
    assert_eq!(got["complete"], true);
    let want = one_host(&["--policy", "expert"], "antmaze-umaze", "192", &dir.join("one.json"));
    assert_eq!(got["episodes"], want["episodes"]);
}
