//! The helpers of the runtime's end-to-end tests (`tests/runtime.rs`, `tests/chaos.rs`):
//! a per-test iceoryx2 domain, the `qphil` binary in it, results files, processes, and the
//! domain's files in shared memory and iceoryx2's folder.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use super::children;

pub fn domain(name: &str) -> String {
    format!("t{}{name}", std::process::id())
}

pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qphil-runtime-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The `qphil` binary in `domain`: this build's, or `QPHIL_BIN` (a copy, for a long local
/// run that must not see a rebuild).
pub fn qphil(domain: &str, args: &[&str]) -> Command {
    let bin = std::env::var_os("QPHIL_BIN").unwrap_or_else(|| env!("CARGO_BIN_EXE_qphil").into());
    let mut c = Command::new(bin);
    c.args(args).env("QPHIL_IPC_DOMAIN", domain);
    c
}

pub fn run_ok(domain: &str, args: &[&str]) -> String {
    let out = qphil(domain, args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "qphil {args:?} failed: {err}");
    err
}

pub fn report(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Alive and not a zombie (an orphan's zombie waits for init to reap it).
pub fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| !s[s.rfind(')').unwrap() + 2..].starts_with('Z'))
        .unwrap_or(false)
}

pub fn wait_for_children(child: &Child, n: usize) -> Vec<u32> {
    let t0 = Instant::now();
    loop {
        let c = children(child.id());
        if c.len() >= n {
            return c;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "workers did not start");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Polls `done` every 20 ms until it holds or `timeout` passes (the caller asserts after).
pub fn wait_until(timeout: Duration, done: impl Fn() -> bool) {
    let t0 = Instant::now();
    while !done() && t0.elapsed() < timeout {
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The files of `domain` in /dev/shm and iceoryx2's folder, except the domain's persistent
/// node counter (`.global_mgmt`, which iceoryx2 keeps per domain by design).
pub fn domain_files(domain: &str) -> Vec<PathBuf> {
    fn walk(dir: &Path, prefix: &str, out: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else { return };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, prefix, out);
            } else {
                let name = e.file_name().to_string_lossy().into_owned();
                if name.starts_with(prefix) && !name.ends_with(".global_mgmt") {
                    out.push(p);
                }
            }
        }
    }
    let prefix = format!("iox2_{domain}_");
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), &prefix, &mut out);
    walk(&std::env::temp_dir().join("iceoryx2"), &prefix, &mut out);
    out
}

/// The domain's persistent node counter in /dev/shm (`.global_mgmt`).
pub fn counter_files(domain: &str) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir("/dev/shm") else { return Vec::new() };
    rd.flatten()
        .map(|e| e.path())
        .filter(|p| {
            let name = p.file_name().unwrap().to_string_lossy();
            name.starts_with(&format!("iox2_{domain}_")) && name.ends_with(".global_mgmt")
        })
        .collect()
}

/// Removes the domain's node counter once its test is over.
pub fn forget_domain(domain: &str) {
    for p in counter_files(domain) {
        let _ = std::fs::remove_file(p);
    }
}

pub fn episodes(v: &serde_json::Value) -> &Vec<serde_json::Value> {
    v["episodes"].as_array().unwrap()
}
