//! `qphil host`: one host of a multi-host evaluation. It listens on zenoh, takes one run at a
//! time ([`super::Job`]), and runs each chunk of tasks it is sent through the local runtime
//! (in process or through its own simulator worker processes, as `qphil eval` does),
//! answering each chunk with its results. A host may be pinned to one checkpoint and one
//! env; it refuses any other.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{anyhow, bail, Result};
use ipc_schemas::TaskSpec;
use learner::agents::{AgentOverrides, TrainedAgent};
use sim_workers::EnvSpec;
use zenoh::query::Query;
use zenoh::sample::SampleKind;
use zenoh::Wait;

use super::bundle::Bundle;
use super::stream::{RunSpec, RunStream};
use super::{env_fingerprint, host_key, parse, run_key, Chunk, EnvWire, Job, PolicyWire, Ready};
use crate::eval::{Execution, LocalRun};

/// Settings of [`serve`].
pub struct HostOptions {
    pub zenoh: zenoh::Config,
    /// The endpoints listened on, for the log line.
    pub listen: Vec<String>,
    pub local: LocalRun,
    /// Where received checkpoints and mazes are kept.
    pub cache: PathBuf,
    /// Serve only this checkpoint folder (none are received).
    pub checkpoint: Option<PathBuf>,
    /// Serve only this env.
    pub env: Option<EnvSpec>,
}

/// The run a host serves.
#[derive(Clone)]
struct ActiveRun {
    run: String,
    spec: Arc<EnvSpec>,
    execution: Execution,
    policy: Loaded,
    seed: u64,
    /// Set when the run's coordinator is gone: its queued chunks are dropped.
    ended: Arc<AtomicBool>,
}

impl ActiveRun {
    /// The run's rollout, once its policy is loaded.
    fn stream(&self) -> Option<RunStream> {
        let agent = match &self.policy {
            Loaded::Expert => None,
            Loaded::Agent(a) => Some(a.clone()),
            Loaded::Awaiting { .. } => return None,
        };
        Some(RunStream::start(RunSpec {
            run: self.run.clone(),
            spec: self.spec.clone(),
            execution: self.execution.clone(),
            agent,
            seed: self.seed,
        }))
    }
}

#[derive(Clone)]
enum Loaded {
    Expert,
    Agent(Arc<dyn TrainedAgent>),
    /// The checkpoint with this hash has yet to arrive.
    Awaiting {
        hash: String,
        overrides: AgentOverrides,
    },
}

enum Request {
    Job(Query),
    Checkpoint(Query),
    Chunk(Query),
}

/// Serves runs until SIGINT / SIGTERM.
pub fn serve(opts: HostOptions) -> Result<()> {
    let pinned = match &opts.checkpoint {
        Some(dir) => Some((dir.clone(), Bundle::read(dir)?.hash())),
        None => None,
    };
    let session = zenoh::open(opts.zenoh).wait().map_err(|e| anyhow!("opening the zenoh session: {e}"))?;
    let zid = session.zid().to_string();
    let key = host_key(&zid);
    let (tx, rx) = mpsc::channel::<Request>();
    let queryable = |name: &str, wrap: fn(Query) -> Request| {
        let tx = tx.clone();
        session
            .declare_queryable(format!("{key}/{name}"))
            .callback(move |q| {
                let _ = tx.send(wrap(q));
            })
            .wait()
            .map_err(|e| anyhow!("declaring {key}/{name}: {e}"))
    };
    let _job = queryable("job", Request::Job)?;
    let _checkpoint = queryable("checkpoint", Request::Checkpoint)?;
    let _chunk = queryable("chunk", Request::Chunk)?;
    let _token = session.liveliness().declare_token(&key).wait().map_err(|e| anyhow!("declaring {key}: {e}"))?;
    let describe = format!("{} ({})", host_name(), opts.local.execution(Vec::new())?.describe());
    eprintln!("qphil host {zid} on {}: {describe}", opts.listen.join(", "));
    if let Some((dir, hash)) = &pinned {
        eprintln!("serving only checkpoint {} ({})", dir.display(), &hash[..12]);
    }

    let mut active: Option<Arc<ActiveRun>> = None;
    // The watch of the active run's coordinator, and the run's rollout once its policy is
    // loaded.
    let mut watch = None;
    let mut stream: Option<RunStream> = None;
    while !runtime::process::termination_requested() {
        // A run whose coordinator is gone ends: its rollout takes no more chunks, finishes
        // the tasks it has, and stops its workers.
        if active.as_ref().is_some_and(|a| a.ended.load(Ordering::Relaxed)) {
            eprintln!("run {} ended (its coordinator is gone)", active.as_ref().unwrap().run);
            active = None;
            watch = None;
            stream = None;
        }
        let request = match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(r) => r,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let (query, answer) = match request {
            Request::Job(q) => {
                let a = take_job(&q, &session, &opts.cache, opts.env.as_ref(), pinned.as_ref(), &opts.local, &active);
                let a = a.map(|(run, coordinator, needs_checkpoint)| {
                    eprintln!("run {}: {}", run.run, run.spec.name);
                    let slots = run.execution.slots();
                    stream = run.stream();
                    active = Some(Arc::new(run));
                    watch = Some(coordinator);
                    serde_json::to_vec(&Ready { host: describe.clone(), needs_checkpoint, slots }).unwrap()
                });
                (q, a)
            }
            Request::Checkpoint(q) => {
                let a = take_checkpoint(&q, &opts.cache, active.as_ref()).map(|run| {
                    stream = run.stream();
                    active = Some(Arc::new(run));
                    b"ok".to_vec()
                });
                (q, a)
            }
            Request::Chunk(q) => {
                let queued = parse::<Chunk>("chunk", &payload(&q)).and_then(|chunk| match (&active, &stream) {
                    (Some(run), Some(s)) if run.run == chunk.run => {
                        Ok((s, chunk.tasks.iter().map(TaskSpec::from).collect()))
                    }
                    (Some(run), None) if run.run == chunk.run => {
                        bail!("run {}: the checkpoint has not arrived", chunk.run)
                    }
                    _ => bail!("this host has no run {}: send its job first", chunk.run),
                });
                match queued {
                    // The run's rollout answers it when its last episode ends.
                    Ok((s, tasks)) => match s.send(q, tasks) {
                        Ok(()) => continue,
                        Err(back) => {
                            let (q, why) = *back;
                            (q, Err(anyhow!(why)))
                        }
                    },
                    Err(e) => (q, Err(e)),
                }
            }
        };
        let sent = match answer {
            Ok(bytes) => query.reply(query.key_expr().clone(), bytes).wait(),
            Err(e) => {
                eprintln!("refused: {e:#}");
                query.reply_err(format!("{e:#}")).wait()
            }
        };
        if let Err(e) = sent {
            eprintln!("warning: answering a request: {e}");
        }
    }
    // The rollout stops with the termination request; its chunks are answered with an
    // error, and the coordinator hands them to another host.
    drop((stream, active, watch));
    std::thread::sleep(Duration::from_millis(200));
    eprintln!("qphil host {zid} stopped");
    Ok(())
}

/// The bytes of a query's payload.
fn payload(q: &Query) -> Vec<u8> {
    q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default()
}

/// This machine's host name, for messages.
fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "host".into())
}

/// Checks a job against this host and prepares its run, with the watch of its coordinator;
/// true when the checkpoint must be sent.
fn take_job(
    q: &Query,
    session: &zenoh::Session,
    cache: &std::path::Path,
    pinned_env: Option<&EnvSpec>,
    pinned: Option<&(PathBuf, String)>,
    local: &LocalRun,
    active: &Option<Arc<ActiveRun>>,
) -> Result<(ActiveRun, zenoh::pubsub::Subscriber<()>, bool)> {
    let job: Job = parse("job", &payload(q))?;
    if job.protocol != super::PROTOCOL || job.version != super::VERSION {
        bail!(
            "this host runs qphil {} (protocol {}), the coordinator qphil {} (protocol {}): run one version on every host",
            super::VERSION,
            super::PROTOCOL,
            job.version,
            job.protocol
        );
    }
    if let Some(a) = active {
        // The run's coordinator may have just gone, its token's loss not yet seen here: ask
        // whether the token is still there before refusing.
        if a.run != job.run && coordinator_alive(session, &a.run) {
            bail!("this host is busy with run {} of another coordinator", a.run);
        }
    }
    let (spec, env_args) = job.env.build(cache)?;
    let fingerprint = env_fingerprint(&spec);
    if let Some(p) = pinned_env {
        if env_fingerprint(p) != job.env_fingerprint {
            bail!(
                "this host serves only {} ({} physics, env fingerprint {}); the run is {} (fingerprint {})",
                p.name,
                p.physics_name(),
                &env_fingerprint(p)[..12],
                describe_env(&job.env),
                &job.env_fingerprint[..job.env_fingerprint.len().min(12)]
            );
        }
    }
    if fingerprint != job.env_fingerprint {
        bail!(
            "this host builds {} with env fingerprint {}, the coordinator with {}: another qphil build or maze",
            describe_env(&job.env),
            &fingerprint[..12],
            &job.env_fingerprint[..job.env_fingerprint.len().min(12)]
        );
    }
    let (policy, needs) = match &job.policy {
        PolicyWire::Expert => {
            if let Some((dir, hash)) = pinned {
                bail!(
                    "this host serves only checkpoint {} ({}); the run is the scripted expert",
                    dir.display(),
                    &hash[..12]
                );
            }
            (Loaded::Expert, false)
        }
        PolicyWire::Checkpoint { hash, overrides } => {
            let overrides = *overrides;
            match pinned {
                Some((dir, mine)) if mine != hash => bail!(
                    "this host serves only checkpoint {} (hash {}); the run's checkpoint has hash {}",
                    dir.display(),
                    &mine[..12],
                    &hash[..hash.len().min(12)]
                ),
                Some((dir, _)) => (Loaded::Agent(crate::agents::load_for(dir, &overrides, &spec)?), false),
                None => {
                    let dir = checkpoint_dir(cache, hash)?;
                    let held = Bundle::read(&dir).map(|b| b.hash() == *hash).unwrap_or(false);
                    if held {
                        (Loaded::Agent(crate::agents::load_for(&dir, &overrides, &spec)?), false)
                    } else {
                        (Loaded::Awaiting { hash: hash.clone(), overrides }, true)
                    }
                }
            }
        }
    };
    let ended = Arc::new(AtomicBool::new(false));
    let flag = ended.clone();
    let coordinator = session
        .liveliness()
        .declare_subscriber(run_key(&job.run))
        .callback(move |s| {
            if s.kind() == SampleKind::Delete {
                flag.store(true, Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(|e| anyhow!("watching run {}: {e}", job.run))?;
    let run = ActiveRun {
        run: job.run.clone(),
        spec: Arc::new(spec),
        execution: local.execution(env_args)?,
        policy,
        seed: job.seed,
        ended,
    };
    Ok((run, coordinator, needs))
}

/// Whether the coordinator of `run` still holds its liveliness token.
fn coordinator_alive(session: &zenoh::Session, run: &str) -> bool {
    match session.liveliness().get(run_key(run)).timeout(Duration::from_secs(1)).wait() {
        Ok(replies) => replies.recv().map(|r| r.result().is_ok()).unwrap_or(false),
        // Cannot tell: count it as alive (the new run is refused with the reason).
        Err(_) => true,
    }
}

fn describe_env(env: &EnvWire) -> String {
    let physics = env.physics.as_deref().map(|p| format!(" ({p} physics)")).unwrap_or_default();
    format!("{}{physics}", env.env)
}

/// Where the checkpoint of content hash `hash` is kept (a hash is 64 hex digits).
fn checkpoint_dir(cache: &std::path::Path, hash: &str) -> Result<PathBuf> {
    if hash.len() != 64 || !hash.bytes().all(|b| b.is_ascii_hexdigit()) {
        bail!("`{}` is not a checkpoint hash", hash.escape_debug());
    }
    Ok(cache.join("checkpoints").join(hash))
}

/// Receives the awaited checkpoint of the active run: its hash checked, kept in the cache,
/// the agent loaded.
fn take_checkpoint(q: &Query, cache: &std::path::Path, active: Option<&Arc<ActiveRun>>) -> Result<ActiveRun> {
    let Some(run) = active else { bail!("a checkpoint arrived before any job") };
    let Loaded::Awaiting { hash, overrides } = &run.policy else {
        bail!("run {} awaits no checkpoint", run.run);
    };
    let bundle = Bundle::decode(&payload(q))?;
    let got = bundle.hash();
    if got != *hash {
        bail!("the checkpoint arrived with hash {}, the job named {}", &got[..12], &hash[..12]);
    }
    let dir = checkpoint_dir(cache, hash)?;
    bundle.write(&dir)?;
    let agent = crate::agents::load_for(&dir, overrides, &run.spec)?;
    Ok(ActiveRun { policy: Loaded::Agent(agent), ..ActiveRun::clone(run) })
}
