//! The fuzz targets ([`qphil::fuzz`]) on the stable toolchain: every input of the seed
//! corpus (`fuzz/corpus/TARGET/`) and every crash found so far (`fuzz/regressions/TARGET/`)
//! replayed, then seeded random mutations of the corpus for a few seconds per target
//! (`QPHIL_FUZZ_SECONDS`, default 6: under a minute for the 8 targets). A failing input is written under the test's temporary
//! folder and named in the failure. The coverage-guided runs are `cargo fuzz` (fuzz/README.md).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use qphil::fuzz::{mutate::mutate, target, Target, TARGETS};
use qphil_data::rng::Rng;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz")
}

/// The files of `fuzz/KIND/TARGET/`, sorted.
fn inputs(kind: &str, target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let dir = root().join(kind).join(target);
    let Ok(entries) = std::fs::read_dir(&dir) else { return Vec::new() };
    let mut files: Vec<PathBuf> = entries.map(|e| e.unwrap().path()).filter(|p| p.is_file()).collect();
    files.sort();
    files.into_iter().map(|p| (p.clone(), std::fs::read(&p).unwrap())).collect()
}

/// Runs `t` on `input`; on a panic saves the input and fails naming it.
fn run_one(t: &Target, input: &[u8], what: &str) -> bool {
    match catch_unwind(AssertUnwindSafe(|| (t.run)(input))) {
        Ok(accepted) => accepted,
        Err(_) => {
            let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fuzz-failures");
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join(format!("{}-{:016x}.bin", t.name, fxhash(input)));
            std::fs::write(&path, input).unwrap();
            panic!("fuzz target `{}` panicked on {what}; the input is saved as {}", t.name, path.display());
        }
    }
}

fn fxhash(b: &[u8]) -> u64 {
    b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| (h ^ x as u64).wrapping_mul(0x100_0000_01b3))
}

#[test]
fn every_target_has_a_seed_corpus_it_accepts() {
    for t in TARGETS {
        let seeds = inputs("corpus", t.name);
        assert!(!seeds.is_empty(), "fuzz/corpus/{} is empty (fuzz/make_corpus.sh writes it)", t.name);
        let accepted = seeds.iter().filter(|(p, b)| run_one(t, b, &p.display().to_string())).count();
        assert!(accepted > 0, "target `{}` rejects every seed of fuzz/corpus/{}", t.name, t.name);
    }
}

#[test]
fn every_regression_input_is_handled() {
    for t in TARGETS {
        for (p, b) in inputs("regressions", t.name) {
            run_one(t, &b, &p.display().to_string());
        }
    }
}

/// Random mutations of `name`'s corpus for the time budget; returns (inputs, accepted).
fn mutate_for(name: &str) -> (usize, usize) {
    let t = target(name).unwrap();
    let seconds: f64 = std::env::var("QPHIL_FUZZ_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(6.0);
    let seeds: Vec<Vec<u8>> = inputs("corpus", name).into_iter().map(|(_, b)| b).collect();
    let mut rng = Rng::new(fxhash(name.as_bytes()));
    let max_len = seeds.iter().map(Vec::len).max().unwrap_or(0) + 256;
    let (t0, budget) = (Instant::now(), Duration::from_secs_f64(seconds));
    let (mut runs, mut accepted) = (0, 0);
    while t0.elapsed() < budget {
        let a = &seeds[rng.below(seeds.len())];
        let b = &seeds[rng.below(seeds.len())];
        let mut input = mutate(a, b, &mut rng, max_len);
        // Stack a few mutations on one input, as an engine does along a corpus entry.
        for depth in 0..4 {
            accepted += run_one(t, &input, &format!("mutation {runs}")) as usize;
            runs += 1;
            if depth < 3 {
                input = mutate(&input, b, &mut rng, max_len);
            }
        }
    }
    eprintln!("fuzz {name}: {runs} inputs in {seconds} s, {accepted} accepted");
    (runs, accepted)
}

macro_rules! mutation_tests {
    ($($name:ident),*) => {$(
        #[test]
        fn $name() {
            let (runs, _) = mutate_for(stringify!($name));
            assert!(runs > 0);
        }
    )*};
}
mod random_mutations {
    use super::mutate_for;
    mutation_tests!(maze, npy, npz, checkpoint, config, results, messages, worker_args);
    #[cfg(feature = "hosts")]
    mutation_tests!(host_messages);
}

#[test]
fn every_target_has_a_mutation_test() {
    let mut names = vec!["maze", "npy", "npz", "checkpoint", "config", "results", "messages", "worker_args"];
    if cfg!(feature = "hosts") {
        names.push("host_messages");
    }
    assert_eq!(TARGETS.iter().map(|t| t.name).collect::<Vec<_>>(), names);
}

/// The seeds made from qphil's own types: built-in mazes, shared-memory messages as the
/// runtime writes them, worker command lines. `fuzz/make_corpus.sh` runs it.
#[test]
#[ignore]
fn write_seed_corpus() {
    use ipc_schemas::{command, message, EnvCommand, EnvStatus, StepHeader, TaskSpec};
    let c = root().join("corpus");
    let write = |target: &str, name: &str, bytes: &[u8]| {
        std::fs::create_dir_all(c.join(target)).unwrap();
        std::fs::write(c.join(target).join(name), bytes).unwrap();
    };
    for m in sim_workers::maze::BUILTIN_MAZES {
        write("maze", &format!("{}.txt", m.name), sim_workers::Maze::named(m.name).unwrap().to_text().as_bytes());
    }
    write("maze", "smallest.txt", b"###\n#r#\n#g#\n###\n");

    // 2 point-mass envs: obs 4, act 2 (the messages target's worker).
    let header = |kind: u32, seq: u64| StepHeader {
        kind,
        worker: 0,
        generation: 1,
        seq,
        envs: 2,
        obs_dim: 4,
        act_dim: 2,
        _pad: 0,
    };
    let header_bytes = |h: StepHeader| {
        let mut b = Vec::new();
        for v in [h.kind, h.worker] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&h.generation.to_le_bytes());
        b.extend_from_slice(&h.seq.to_le_bytes());
        for v in [h.envs, h.obs_dim, h.act_dim, h._pad] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    };
    let words_bytes = |w: &[u64]| w.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let task = |id: u64, start: [f64; 2], goal: [f64; 2]| TaskSpec {
        task_id: id,
        seed: 7 + id,
        start,
        goal,
        group: 0,
        _pad: 0,
    };
    for (name, seq, kinds) in [
        ("start.bin", 1, [command::START, command::IDLE]),
        ("step.bin", 2, [command::STEP, command::START]),
        ("idle.bin", 3, [command::IDLE, command::STEP]),
    ] {
        let mut words = vec![0u64; ipc_schemas::action_words(2, 2)];
        let v = ipc_schemas::ActionsMut::view(&mut words, 2, 2).unwrap();
        v.commands[0] = EnvCommand { kind: kinds[0], _pad: 0, task: task(0, [4.0, 4.0], [8.0, 8.0]) };
        v.commands[1] = EnvCommand { kind: kinds[1], _pad: 0, task: task(1, [8.0, 0.0], [0.0, 8.0]) };
        v.actions.copy_from_slice(&[0.5, -0.5, 1.0, 0.0]);
        let mut b = header_bytes(header(message::ACTIONS, seq));
        b.extend(words_bytes(&words));
        write("messages", name, &b);
    }
    let mut words = vec![0u64; ipc_schemas::observation_words(2, 4)];
    let v = ipc_schemas::ObservationsMut::view(&mut words, 2, 4).unwrap();
    v.statuses[0] = EnvStatus { task_id: 0, steps: 1, flags: ipc_schemas::status::ACTIVE, goal_distance: 3.5, _pad: 0 };
    v.statuses[1] =
        EnvStatus { task_id: 1, steps: 9, flags: ipc_schemas::status::SUCCESS, goal_distance: 0.2, _pad: 0 };
    v.obs.copy_from_slice(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]);
    let mut b = header_bytes(header(message::OBSERVATIONS, 2));
    b.extend(words_bytes(&words));
    write("messages", "observations.bin", &b);

    let wargs = runtime::WorkerArgs {
        run: runtime::RunId::new(),
        worker: 1,
        generation: 2,
        envs: 64,
        learner_pid: 1234,
        spin_us: 50,
    };
    for (name, env) in [
        ("point.bin", qphil::sim_worker::env_args("pointmaze-umaze", None, None)),
        ("ant.bin", qphil::sim_worker::env_args("antmaze-medium", None, Some(sim_workers::ant::Physics::Gymnasium))),
    ] {
        let mut args = wargs.to_args();
        args.extend(env);
        write("worker_args", name, args.join("\0").as_bytes());
    }
}

/// Writes the seeds of the `host_messages` target (`cargo test --release --test fuzz --
/// --ignored write_host_seed_corpus`).
#[cfg(feature = "hosts")]
#[test]
#[ignore]
fn write_host_seed_corpus() {
    use learner::agents::AgentOverrides;
    use qphil::hosts::{bundle::Bundle, Chunk, ChunkDone, EnvWire, Job, PolicyWire, TaskWire};
    let dir = root().join("corpus").join("host_messages");
    std::fs::create_dir_all(&dir).unwrap();
    let write = |name: &str, kind: u8, bytes: &[u8]| {
        std::fs::write(dir.join(name), [&[kind][..], bytes].concat()).unwrap();
    };
    let bundle = Bundle {
        files: vec![
            ("agent.json".into(), br#"{"kind": "gcbc"}"#.to_vec()),
            ("config.toml".into(), b"seed = 0\n".to_vec()),
        ],
    };
    write("bundle.bin", 0, &bundle.encode());
    let job = |policy| Job {
        protocol: qphil::hosts::PROTOCOL,
        version: qphil::hosts::VERSION.into(),
        run: "1a2b3c".into(),
        env: EnvWire { env: "antmaze-medium".into(), maze: None, physics: Some("d4rl".into()) },
        env_fingerprint: "0".repeat(64),
        policy,
        seed: 3,
    };
    write("job-expert.json", 1, &serde_json::to_vec(&job(PolicyWire::Expert)).unwrap());
    let overrides = AgentOverrides { constrain_plans: true, keep_goal_policy: Some(false), ..Default::default() };
    let agent = PolicyWire::Checkpoint { hash: bundle.hash(), overrides };
    let mut custom = job(agent);
    custom.env = EnvWire { env: "pointmaze-custom".into(), maze: Some("###\n#r#\n#g#\n###\n".into()), physics: None };
    write("job-agent.json", 1, &serde_json::to_vec(&custom).unwrap());
    let task = |id: u64| TaskWire { task_id: id, seed: 7 + id, start: [4.0, 4.0], goal: [8.0, 0.5], group: 0 };
    write(
        "chunk.json",
        2,
        &serde_json::to_vec(&Chunk { run: "1a2b3c".into(), tasks: vec![task(0), task(1)] }).unwrap(),
    );
    let episode = |id: u64| qphil::eval::EpisodeResult {
        task_id: id,
        group: 0,
        start: [4.0, 4.0],
        goal: [8.0, 0.5],
        success: id == 0,
        steps: 120,
        final_distance: 0.42,
        physics_error: false,
        final_position: [7.9, 0.7],
        plan: None,
        position_before_end: None,
    };
    let done = ChunkDone { episodes: vec![episode(0), episode(1)], worker_restarts: 1, seconds: 0.5 };
    write("done.json", 3, &serde_json::to_vec(&done).unwrap());
}
