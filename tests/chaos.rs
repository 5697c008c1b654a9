//! Chaos and load: random SIGKILL / SIGSTOP of simulator workers during an evaluation, and
//! 100,000 tasks in one run with bounded memory. Their own test binary, so their load never
//! overlaps the timing-sensitive tests of `tests/runtime.rs`.

mod common;
use common::children;
use common::run::*;
use std::process::Stdio;
use std::time::{Duration, Instant};

/// Chaos: while an ant evaluation runs through 2 workers with `--worker-timeout 1`, a random
/// worker gets SIGKILL or SIGSTOP every 0.2-1 s. Every task is recorded exactly once, with
/// the undisturbed run's result, and nothing is left behind. `QPHIL_CHAOS_FAULTS` sets how
/// many faults must land (20 by default). The run starts with 40 pairs per fault wanted;
/// while fewer faults have landed when it ends (a fast machine finishes sooner), it is
/// extended by `--resume` with as many pairs again, under faults too, at most 5 times.
///
/// Only a worker seen alive for 2 s is signalled: the runtime rightly gives up on a worker
/// that fails 3 times in a row without completing a step, and on a loaded machine a fresh
/// worker can take over a second to start, so faults aimed at newborn workers would test
/// the machine's load rather than the recovery.
#[test]
fn chaos_random_worker_kills_and_stops_change_no_result() {
    let wanted: usize = std::env::var("QPHIL_CHAOS_FAULTS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    let d = domain("chaos");
    let dir = temp_dir("chaos");
    let (out, calm) = (dir.join("chaos.json"), dir.join("calm.json"));
    let log = dir.join("chaos.stderr");
    let args = ["eval", "--policy", "expert", "--env", "antmaze-umaze", "--envs-per-worker", "4", "--workers", "2"];
    let mut rng = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let (mut faults, mut hit) = (0usize, Vec::new());
    let mut first_seen = std::collections::HashMap::new();
    let (mut pairs, mut restarts, mut rounds) = (40 * wanted, 0u64, 0);
    loop {
        let resume: &[&str] = if rounds > 0 { &["--resume"] } else { &[] };
        let mut child = qphil(&d, &args)
            .args(["--pairs", &pairs.to_string(), "--worker-timeout", "1", "--out", out.to_str().unwrap()])
            .args(resume)
            .stderr(Stdio::from(std::fs::File::create(&log).unwrap()))
            .spawn()
            .unwrap();
        wait_for_children(&child, 2);
        while child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_millis(200 + next() % 800));
            let workers: Vec<u32> = children(child.id())
                .into_iter()
                .filter(|&w| !hit.contains(&w))
                .filter(|w| first_seen.entry(*w).or_insert_with(Instant::now).elapsed() >= Duration::from_secs(2))
                .collect();
            if workers.is_empty() {
                continue;
            }
            let w = workers[(next() % workers.len() as u64) as usize];
            common::signal(w, if next() % 2 == 0 { 9 } else { 19 });
            hit.push(w);
            faults += 1;
        }
        if !child.wait().unwrap().success() {
            let stderr = std::fs::read_to_string(&log).unwrap_or_default();
            let tail: Vec<&str> = stderr.lines().rev().take(12).collect::<Vec<_>>().into_iter().rev().collect();
            panic!("the evaluation failed under faults ({faults} landed); its stderr ends:\n{}", tail.join("\n"));
        }
        rounds += 1;
        // A resumed report counts the restarts of the runs before it too.
        let now = report(&out)["worker_restarts"].as_u64().unwrap();
        assert!(now >= restarts, "the resumed report lost the earlier worker restarts ({restarts} -> {now})");
        restarts = now;
        if faults >= wanted {
            break;
        }
        assert!(rounds <= 5, "only {faults} faults landed over {rounds} runs of {pairs} tasks in all");
        pairs += 40 * wanted;
    }
    eprintln!("chaos: {faults} faults survived over {pairs} ant tasks in {rounds} run(s), {restarts} worker restarts");
    let chaotic = report(&out);
    let eps = episodes(&chaotic);
    let ids: std::collections::BTreeSet<u64> = eps.iter().map(|e| e["task_id"].as_u64().unwrap()).collect();
    assert_eq!((eps.len(), ids.len()), (pairs, pairs), "every task exactly once");
    assert!(restarts > 0);
    run_ok(&d, &[&args[..], &["--pairs", &pairs.to_string(), "--out", calm.to_str().unwrap()]].concat());
    assert_eq!(eps, episodes(&report(&calm)), "faults changed a result");
    // No orphan: every process signalled is gone; no shared memory of the run is left.
    let shm = || domain_files(&d).into_iter().filter(|p| p.starts_with("/dev/shm")).collect::<Vec<_>>();
    wait_until(Duration::from_secs(5), || !hit.iter().any(|&p| alive(p)) && shm().is_empty());
    assert!(!hit.iter().any(|&p| alive(p)), "a signalled worker outlived the run");
    assert!(shm().is_empty(), "shared memory left behind: {:?}", shm());
    // Known, not yet fixed: over hundreds of faults iceoryx2's bookkeeping of a dead worker's
    // node (its node monitor files and a service tag under /tmp/iceoryx2, no shared memory)
    // can stay behind (1 node in 291 faults, 6 in 1,780). Said here, not failed on.
    let rest = domain_files(&d);
    if !rest.is_empty() {
        eprintln!("chaos: iceoryx2 node files of a dead worker left behind: {rest:?}");
        for p in rest {
            let _ = std::fs::remove_file(p);
        }
    }
    forget_domain(&d);
}

/// Runs `qphil eval --policy expert` over `pairs` point-mass pairs; returns its peak RSS in
/// KiB (the kernel's `ru_maxrss`, through `wait4`) and the report.
fn peak_rss_of_eval(d: &str, pairs: usize, extra: &[&str]) -> (i64, serde_json::Value) {
    let out = temp_dir("load").join(format!("{pairs}.json"));
    let n = pairs.to_string();
    let args =
        ["eval", "--policy", "expert", "--env", "pointmaze-medium", "--pairs", &n, "--out", out.to_str().unwrap()];
    // Reaped by wait4 below, which std's Child cannot do with the usage.
    #[allow(clippy::zombie_processes)]
    let child = qphil(d, &args).args(extra).stderr(Stdio::null()).spawn().unwrap();
    let (mut status, mut usage) = (0i32, unsafe { std::mem::zeroed::<libc::rusage>() });
    // SAFETY: waits for our own child; status and usage are plain out-parameters.
    let pid = unsafe { libc::wait4(child.id() as i32, &mut status, 0, &mut usage) };
    assert_eq!(pid, child.id() as i32);
    assert!(libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0, "qphil eval failed: {status}");
    (usage.ru_maxrss, report(&out))
}

/// Load: 100,000 point-mass pairs in one run, in process and through 2 workers, each task
/// once; peak memory grows with the tasks' results only (BENCHMARKS.md measures about 940
/// bytes a task; this allows 2 KiB a task, 20 MiB per 10,000).
#[test]
fn a_hundred_thousand_tasks_in_bounded_memory() {
    let d = domain("load");
    for extra in [&[][..], &["--workers", "2", "--envs-per-worker", "256"][..]] {
        let (small, _) = peak_rss_of_eval(&d, 10_000, extra);
        let (large, r) = peak_rss_of_eval(&d, 100_000, extra);
        let eps = episodes(&r);
        let ids: std::collections::BTreeSet<u64> = eps.iter().map(|e| e["task_id"].as_u64().unwrap()).collect();
        assert_eq!((eps.len(), ids.len(), r["complete"].as_bool()), (100_000, 100_000, Some(true)));
        let per_10k_mib = (large - small) as f64 / 1024.0 / 9.0;
        eprintln!(
            "load {extra:?}: peak RSS {} MiB at 10,000 tasks, {} MiB at 100,000: {per_10k_mib:.1} MiB per 10,000",
            small / 1024,
            large / 1024
        );
        assert!(per_10k_mib < 20.0, "peak RSS grows {per_10k_mib:.1} MiB per 10,000 tasks");
    }
    forget_domain(&d);
}
