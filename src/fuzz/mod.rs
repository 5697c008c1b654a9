//! Fuzz targets: every parser of what users and other processes hand qphil (maze text,
//! `.npy`/`.npz`, safetensors checkpoints, settings TOML, `results.json` for `--resume`, the
//! shared-memory message views, the worker's command line, what a `qphil host` and its
//! coordinator send each other), each as a function of arbitrary bytes. The coverage-guided runs (`cargo fuzz`, `fuzz/`) and the stable replay and random
//! mutation test (`tests/fuzz.rs`, in CI) call the same functions.
//!
//! A target returns whether its input was accepted. It panics only on a bug: a rejection
//! whose message is empty, an accepted input that does not survive a write and a re-read, or
//! any panic, overflow or abort inside the parser itself.

pub mod mutate;

use ipc_schemas::{message, Actions, EnvStatus, Observations, StepHeader};
use learner::agents::{gcbc, gciql, hiql, KINDS};
use learner::nn::checkpoint;
use qphil_data::npz;
use qphil_data::Dataset;
use sim_workers::{sample_tasks, EnvBatch, EnvSpec, Maze, TaskSet};

/// One fuzz target: a name (its folder under `fuzz/corpus/`) and its function.
pub struct Target {
    pub name: &'static str,
    pub run: fn(&[u8]) -> bool,
}

/// Every target.
pub const TARGETS: &[Target] = &[
    Target { name: "maze", run: maze },
    Target { name: "npy", run: npy },
    Target { name: "npz", run: npz_archive },
    Target { name: "checkpoint", run: checkpoint_file },
    Target { name: "config", run: config },
    Target { name: "results", run: results },
    Target { name: "messages", run: messages },
    Target { name: "worker_args", run: worker_args },
    #[cfg(feature = "hosts")]
    Target { name: "host_messages", run: host_messages },
];

/// The target called `name`.
pub fn target(name: &str) -> Option<&'static Target> {
    TARGETS.iter().find(|t| t.name == name)
}

/// A rejection must say what is wrong.
fn rejected(message: impl std::fmt::Display) -> bool {
    let m = message.to_string();
    assert!(!m.trim().is_empty(), "a rejection without a message");
    false
}

/// Maze text: a parsed maze prints back to text that parses to the same maze.
pub fn maze(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else { return false };
    match Maze::parse("fuzz", text) {
        Ok(m) => {
            let again = Maze::parse("fuzz", &m.to_text()).expect("a maze's own text parses");
            assert_eq!(again.to_text(), m.to_text());
            let _ = (m.episode_limit(), m.longest_shortest_path(), m.vertex_cells(), m.wall_rects());
            true
        }
        Err(e) => rejected(e),
    }
}

/// One `.npy` payload: an array written back reads back the same.
pub fn npy(data: &[u8]) -> bool {
    match npz::parse_npy(data) {
        Ok(a) => {
            let again = npz::parse_npy(&npz::npy_bytes(&a)).expect("an array's own bytes parse");
            assert!(same_arrays(&a, &again), "npy round trip changed the array");
            true
        }
        Err(e) => rejected(e),
    }
}

/// NaN-aware equality (the arrays hold arbitrary bits).
fn same_arrays(a: &npz::NpyArray, b: &npz::NpyArray) -> bool {
    format!("{a:?}") == format!("{b:?}")
}

/// A `.npz` archive (zip, deflate, zip64) and, on top, the dataset schema.
pub fn npz_archive(data: &[u8]) -> bool {
    let arrays = match npz::read_npz(data) {
        Ok(a) => a,
        Err(e) => return rejected(e),
    };
    let named: Vec<(&str, &npz::NpyArray)> = arrays.iter().map(|(k, a)| (k.as_str(), a)).collect();
    let mut bytes = Vec::new();
    npz::write_npz(&mut bytes, &named).expect("writing to memory");
    let again = npz::read_npz(&bytes).expect("an archive's own bytes read");
    assert_eq!(again.len(), arrays.len());
    for ((k1, a1), (k2, a2)) in arrays.iter().zip(&again) {
        assert_eq!(k1, k2);
        assert!(same_arrays(a1, a2), "npz round trip changed `{k1}`");
    }
    match Dataset::from_npz_bytes(data, "fuzz.npz") {
        Ok(d) => {
            let _ = d.episodes();
            true
        }
        Err(e) => rejected(e),
    }
}

/// A safetensors checkpoint: the raw reader (its tensors and config round-trip), then every
/// model's loader, which checks the config and the tensors' names and shapes.
pub fn checkpoint_file(data: &[u8]) -> bool {
    let (tensors, config) = match checkpoint::from_bytes(data) {
        Ok(t) => t,
        Err(e) => return rejected(e),
    };
    let (again, config_again) =
        checkpoint::from_bytes(&checkpoint::to_bytes(&tensors, &config)).expect("a checkpoint's own bytes read");
    assert_eq!(config, config_again);
    assert_eq!(format!("{tensors:?}"), format!("{again:?}"));
    let loads: [Result<(), checkpoint::CheckpointError>; 7] = [
        gcbc::Gcbc::from_bytes(data).map(drop),
        gciql::Gciql::from_bytes(data).map(drop),
        hiql::Hiql::from_bytes(data).map(drop),
        learner::landmarks::Landmarks::from_bytes(data).map(drop),
        learner::planner::Planner::from_bytes(data).map(drop),
        learner::quantizer::VqTokenizer::from_bytes(data).map(drop),
        learner::iql::GoalPolicy::from_bytes(data, "goal_policy").map(drop),
    ];
    let mut any = false;
    for l in loads {
        match l {
            Ok(()) => any = true,
            Err(e) => {
                rejected(e);
            }
        }
    }
    any
}

/// A settings file, as every agent kind and `qphil finetune` read it.
pub fn config(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else { return false };
    let mut any = false;
    for k in KINDS {
        match (k.print_config)(Some(text)) {
            Ok(printed) => {
                // What --print-config prints is a settings file that reads the same.
                let again = (k.print_config)(Some(&printed)).expect("printed settings read back");
                assert_eq!(again, printed, "{}: printed settings changed on a re-read", k.name);
                any = true
            }
            Err(e) => {
                rejected(e);
            }
        }
    }
    match learner::finetune::FinetuneConfig::from_toml(text) {
        Ok(_) => any = true,
        Err(e) => {
            rejected(e);
        }
    }
    any
}

/// A `results.json` handed to `--resume`, against the tasks of a small run.
pub fn results(data: &[u8]) -> bool {
    let report: crate::eval::Report = match serde_json::from_slice(data) {
        Ok(r) => r,
        Err(e) => return rejected(e),
    };
    let spec = EnvSpec::parse("pointmaze-umaze", None, None).expect("a built-in env");
    let set = TaskSet::Random { count: 8 };
    let tasks = sample_tasks(&spec.maze, set, 0).expect("tasks");
    if let Err(e) = report.check_same_run(&spec, "expert", set, 0) {
        return rejected(format!("{e:#}"));
    }
    match crate::eval::resumed(report.episodes, &tasks) {
        Ok((left, done)) => {
            assert_eq!(left.len() + done.len(), tasks.len());
            true
        }
        Err(e) => rejected(format!("{e:#}")),
    }
}

/// Shapes of the message target's point-mass worker.
const MESSAGE_ENVS: usize = 2;

/// Reads a [`StepHeader`] from the first 40 bytes.
fn header_of(b: &[u8]) -> StepHeader {
    let u32_at = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().unwrap());
    let u64_at = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap());
    StepHeader {
        kind: u32_at(0),
        worker: u32_at(4),
        generation: u64_at(8),
        seq: u64_at(16),
        envs: u32_at(24),
        obs_dim: u32_at(28),
        act_dim: u32_at(32),
        _pad: u32_at(36),
    }
}

/// A shared-memory message as a worker and the learner receive it: 40 header bytes, then the
/// payload's `u64` words. The header is checked as the runtime checks it; an action message
/// that passes is applied to a point-mass worker's envs (any task, any action), and an
/// observation message is read as the learner reads it.
pub fn messages(data: &[u8]) -> bool {
    if data.len() < 40 {
        return false;
    }
    let header = header_of(data);
    let words: Vec<u64> = data[40..].chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().unwrap())).collect();
    let spec = std::sync::Arc::new(EnvSpec::parse("pointmaze-umaze", None, None).expect("a built-in env"));
    let (obs_dim, act_dim) = (spec.obs_dim(), spec.act_dim());
    let expected = |kind: u32| StepHeader {
        kind,
        worker: 0,
        generation: 1,
        seq: header.seq,
        envs: MESSAGE_ENVS as u32,
        obs_dim: obs_dim as u32,
        act_dim: act_dim as u32,
        _pad: 0,
    };
    match header.kind {
        message::ACTIONS => {
            if let Err(e) = header.check(&expected(message::ACTIONS)) {
                return rejected(e);
            }
            let msg = match Actions::view(&words, MESSAGE_ENVS, act_dim) {
                Ok(m) => m,
                Err(e) => return rejected(e),
            };
            let mut batch = EnvBatch::new(spec, MESSAGE_ENVS);
            let mut obs = vec![0.0f32; MESSAGE_ENVS * obs_dim];
            let mut statuses = vec![EnvStatus::default(); MESSAGE_ENVS];
            // Twice: the second applies the same commands to envs the first one changed.
            for _ in 0..2 {
                batch
                    .apply(msg.commands, msg.actions, &mut obs, &mut statuses)
                    .expect("the view has the batch's shape");
            }
            true
        }
        message::OBSERVATIONS | message::HELLO => {
            if let Err(e) = header.check(&expected(header.kind)) {
                return rejected(e);
            }
            match Observations::view(&words, MESSAGE_ENVS, obs_dim) {
                Ok(v) => {
                    let _ = v.statuses.iter().filter(|s| s.is_done()).count();
                    true
                }
                Err(e) => rejected(e),
            }
        }
        _ => false,
    }
}

/// The worker's command line, NUL-separated. `--maze-file` values are left out: reading an
/// arbitrary path (a FIFO, /dev/stdin) is the maze target's file reader, not this parser.
pub fn worker_args(data: &[u8]) -> bool {
    let args: Vec<String> = data.split(|&b| b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
    if args.iter().any(|a| a == "--maze-file") {
        return false;
    }
    match crate::sim_worker::parse_args(&args) {
        Ok((wargs, spec)) => {
            assert!(wargs.envs >= 1 && wargs.envs <= runtime::MAX_WORKER_ENVS);
            let _ = spec.obs_dim();
            true
        }
        Err(e) => rejected(e),
    }
}

/// What travels between `qphil host` and `qphil eval --hosts`: the first byte picks the
/// message (a checkpoint bundle, a job, a chunk, a chunk's results), the rest is its bytes.
/// A bundle that decodes encodes back to the same bytes (the encoding is canonical); a
/// message that parses survives a write and a re-read.
#[cfg(feature = "hosts")]
pub fn host_messages(data: &[u8]) -> bool {
    use crate::hosts::{bundle::Bundle, parse, Chunk, ChunkDone, Job};
    fn again<T: serde::Serialize + serde::de::DeserializeOwned>(what: &str, m: &T) -> T {
        parse(what, &serde_json::to_vec(m).expect("a message serialises")).expect("a message's own bytes parse")
    }
    let Some((&kind, rest)) = data.split_first() else { return false };
    match kind % 4 {
        0 => match Bundle::decode(rest) {
            Ok(b) => {
                assert_eq!(b.encode(), rest, "a bundle's encoding is canonical");
                true
            }
            Err(e) => rejected(format!("{e:#}")),
        },
        1 => match parse::<Job>("job", rest) {
            Ok(j) => {
                let k = again("job", &j);
                assert_eq!((k.env, k.policy, k.seed), (j.env.clone(), j.policy, j.seed));
                // The host builds a built-in env from it (a custom maze would be written).
                if j.env.maze.is_none() {
                    let physics = j.env.physics.as_deref().and_then(sim_workers::ant::Physics::parse);
                    let _ = EnvSpec::parse(&j.env.env, None, physics);
                }
                true
            }
            Err(e) => rejected(format!("{e:#}")),
        },
        2 => match parse::<Chunk>("chunk", rest) {
            Ok(c) => {
                let tasks: Vec<ipc_schemas::TaskSpec> = c.tasks.iter().map(Into::into).collect();
                let back: Vec<crate::hosts::TaskWire> = tasks.iter().map(Into::into).collect();
                assert_eq!(format!("{back:?}"), format!("{:?}", again("chunk", &c).tasks));
                true
            }
            Err(e) => rejected(format!("{e:#}")),
        },
        _ => match parse::<ChunkDone>("chunk results", rest) {
            Ok(d) => {
                let e = again("chunk results", &d);
                assert_eq!(format!("{:?}", e.episodes), format!("{:?}", d.episodes));
                true
            }
            Err(e) => rejected(format!("{e:#}")),
        },
    }
}
