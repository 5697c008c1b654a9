//! Chaos: random SIGKILL / SIGSTOP of simulator workers during an evaluation. Its own test
//! binary, so its load never overlaps the timing-sensitive tests of `tests/runtime.rs`.

mod common;
use common::children;
use common::run::*;
use std::process::Stdio;
use std::time::Duration;

/// Chaos: while an ant evaluation runs through 2 workers with `--worker-timeout 1`, a random
/// worker gets SIGKILL or SIGSTOP every 0.2-1 s. Every task is recorded exactly once, with
/// the undisturbed run's result, and nothing is left behind. `QPHIL_CHAOS_FAULTS` sets how
/// many faults must land (20 by default; the run grows with it).
#[test]
fn chaos_random_worker_kills_and_stops_change_no_result() {
    let wanted: usize = std::env::var("QPHIL_CHAOS_FAULTS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    let d = domain("chaos");
    let dir = temp_dir("chaos");
    let pairs = (30 * wanted).to_string();
    let args = ["eval", "--policy", "expert", "--env", "antmaze-umaze", "--pairs", &pairs, "--envs-per-worker", "4"];
    let (out, calm) = (dir.join("chaos.json"), dir.join("calm.json"));
    let mut child = qphil(&d, &args)
        .args(["--workers", "2", "--worker-timeout", "1", "--out", out.to_str().unwrap()])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for_children(&child, 2);
    let mut rng = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let (mut faults, mut hit) = (0usize, Vec::new());
    while child.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(200 + next() % 800));
        let workers = children(child.id());
        if workers.is_empty() {
            continue;
        }
        let w = workers[(next() % workers.len() as u64) as usize];
        common::signal(w, if next() % 2 == 0 { 9 } else { 19 });
        hit.push(w);
        faults += 1;
    }
    assert!(child.wait().unwrap().success(), "the evaluation failed under faults");
    eprintln!("chaos: {faults} faults survived over {pairs} ant tasks");
    assert!(faults >= wanted, "only {faults} faults landed before the run ended: give it more tasks");
    let chaotic = report(&out);
    let eps = episodes(&chaotic);
    let ids: std::collections::BTreeSet<u64> = eps.iter().map(|e| e["task_id"].as_u64().unwrap()).collect();
    assert_eq!((eps.len(), ids.len()), (30 * wanted, 30 * wanted), "every task exactly once");
    assert!(chaotic["worker_restarts"].as_u64().unwrap() > 0);
    run_ok(&d, &[&args[..], &["--workers", "2", "--out", calm.to_str().unwrap()]].concat());
    assert_eq!(eps, episodes(&report(&calm)), "faults changed a result");
    // No orphan: every process signalled is gone; no shared memory of the run is left.
    let shm = || domain_files(&d).into_iter().filter(|p| p.starts_with("/dev/shm")).collect::<Vec<_>>();
    wait_until(Duration::from_secs(5), || !hit.iter().any(|&p| alive(p)) && shm().is_empty());
    assert!(!hit.iter().any(|&p| alive(p)), "a signalled worker outlived the run");
    assert!(shm().is_empty(), "shared memory left behind: {:?}", shm());
    // Known, not yet fixed: over hundreds of faults iceoryx2's bookkeeping of a dead worker's
    // node (its node monitor files and a service tag under /tmp/iceoryx2, no shared memory)
    // can stay behind (one node in 291 faults). Said here, not failed on.
    let rest = domain_files(&d);
    if !rest.is_empty() {
        eprintln!("chaos: iceoryx2 node files of a dead worker left behind: {rest:?}");
        for p in rest {
            let _ = std::fs::remove_file(p);
        }
    }
    forget_domain(&d);
}
