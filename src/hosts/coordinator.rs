//! `qphil eval --hosts`: the coordinator. It opens one zenoh client session per host (so each
//! endpoint is one known host), sends each the run's job (and the checkpoint, once, where the
//! host lacks it), then hands out chunks of tasks, at least [`IN_FLIGHT`] per host and
//! twice its env slots' worth, so that a host never waits for its next tasks. Results are recorded once per task id. A host that is
//! lost (its liveliness token gone, an error, or no answer within the deadline) has its
//! unfinished chunks handed to the others; the run fails only when no host is left.

use std::collections::{HashSet, VecDeque};
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Result};
use ipc_schemas::TaskSpec;
use sim_workers::{EnvSpec, TaskSet};
use zenoh::sample::SampleKind;
use zenoh::Wait;

use super::bundle::Bundle;
use super::{parse, run_key, zenoh_config, Chunk, ChunkDone, Job, Ready, TaskWire, ANY_HOST};
use crate::eval::{EpisodeResult, PartialWriter, Report, RunRecord};
use crate::progress::ProgressLine;

/// Chunks in flight per host, at least: one running, one queued behind it. A host with more
/// env slots than two chunks fill gets more (twice its slots in tasks).
pub const IN_FLIGHT: usize = 2;

/// How long a host may take to answer the job or to store the checkpoint.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(60);

/// Where and how a run is spread.
#[derive(Clone, Debug)]
pub struct HostsPlan {
    /// One zenoh endpoint per host (`tcp/IP:PORT`).
    pub endpoints: Vec<String>,
    /// A zenoh config file for the sessions (its endpoints replaced by each host's).
    pub zenoh_file: Option<PathBuf>,
    /// Tasks per chunk.
    pub chunk: usize,
    /// A chunk not answered within this is lost with its host.
    pub deadline: Duration,
}

/// One evaluation over hosts.
pub struct HostsRequest {
    pub spec: std::sync::Arc<EnvSpec>,
    pub set: TaskSet,
    pub seed: u64,
    /// The policy's name in `results.json` (as `qphil eval` names it on one host).
    pub policy: String,
    pub job: Job,
    /// The checkpoint, for a trained agent.
    pub bundle: Option<Bundle>,
    pub plan: HostsPlan,
    pub resume: Option<Report>,
    pub show_progress: bool,
    /// Where to rewrite the report as chunks finish (as `qphil eval` does).
    pub partial: Option<PathBuf>,
}

/// A connected host.
struct Link {
    endpoint: String,
    session: zenoh::Session,
    /// The host's key (`qphil/host/<zid>`).
    key: String,
    describe: String,
    alive: bool,
    /// How many chunks it may have in flight.
    depth: usize,
    in_flight: Vec<usize>,
    _run_token: zenoh::liveliness::LivelinessToken,
}

enum Event {
    Done { host: usize, chunk: usize, answer: Result<Vec<u8>, String>, round_trip: Duration },
    Lost { host: usize },
}

/// Why a query got no result.
enum AskError {
    Refused(String),
    NoAnswer,
}

/// Sends `payload` to queryable `key` and waits for its one answer.
fn ask(session: &zenoh::Session, key: &str, payload: Vec<u8>, timeout: Duration) -> Result<Vec<u8>, AskError> {
    let replies = session
        .get(key)
        .payload(payload)
        .timeout(timeout)
        .wait()
        .map_err(|e| AskError::Refused(format!("sending to {key}: {e}")))?;
    match replies.recv() {
        Ok(reply) => match reply.result() {
            Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
            Err(e) => Err(AskError::Refused(e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default())),
        },
        Err(_) => Err(AskError::NoAnswer),
    }
}

/// Connects to the host at `endpoint` and hands it the job (and the checkpoint if it lacks
/// it).
fn connect(endpoint: &str, plan: &HostsPlan, job: &[u8], run: &str, bundle: Option<&[u8]>) -> Result<Link> {
    let config = zenoh_config(plan.zenoh_file.as_deref(), "client", &[], &[endpoint.to_string()])?;
    let session = zenoh::open(config).wait().map_err(|e| anyhow!("cannot reach the host at {endpoint}: {e}"))?;
    let run_token = session
        .liveliness()
        .declare_token(run_key(run))
        .wait()
        .map_err(|e| anyhow!("{endpoint}: declaring the run's token: {e}"))?;
    let tokens = session
        .liveliness()
        .get(ANY_HOST)
        .timeout(Duration::from_secs(5))
        .wait()
        .map_err(|e| anyhow!("{endpoint}: asking for its host: {e}"))?;
    let mut keys = Vec::new();
    while let Ok(reply) = tokens.recv() {
        if let Ok(sample) = reply.result() {
            keys.push(sample.key_expr().to_string());
        }
    }
    let key = match keys.as_slice() {
        [one] => one.clone(),
        [] => bail!("no qphil host answers at {endpoint} (is `qphil host --listen {endpoint}` running?)"),
        many => {
            bail!("{endpoint} reaches {} qphil hosts ({}); give each host's own endpoint", many.len(), many.join(", "))
        }
    };
    let refused = |what: &str, e: AskError| match e {
        AskError::Refused(m) => anyhow!("the host at {endpoint} refused the {what}: {m}"),
        AskError::NoAnswer => anyhow!("the host at {endpoint} did not answer the {what} within {HANDSHAKE_TIMEOUT:?}"),
    };
    let ready: Ready = parse(
        "ready",
        &ask(&session, &format!("{key}/job"), job.to_vec(), HANDSHAKE_TIMEOUT).map_err(|e| refused("run", e))?,
    )?;
    if ready.needs_checkpoint {
        let bytes =
            bundle.ok_or_else(|| anyhow!("the host at {endpoint} asks for a checkpoint the run does not have"))?;
        ask(&session, &format!("{key}/checkpoint"), bytes.to_vec(), HANDSHAKE_TIMEOUT)
            .map_err(|e| refused("checkpoint", e))?;
    }
    Ok(Link {
        endpoint: endpoint.into(),
        session,
        key,
        describe: ready.host,
        alive: true,
        depth: IN_FLIGHT.max((2 * ready.slots).div_ceil(plan.chunk.max(1))),
        in_flight: Vec::new(),
        _run_token: run_token,
    })
}

/// Checks that a chunk's answer holds one result for each of its tasks (in any order), and
/// of those tasks: the same id, start, goal and group.
fn check_results(tasks: &[TaskSpec], done: &ChunkDone) -> Result<()> {
    if done.episodes.len() != tasks.len() {
        bail!("{} results for a chunk of {} tasks", done.episodes.len(), tasks.len());
    }
    let mut by_id: std::collections::HashMap<u64, &TaskSpec> = tasks.iter().map(|t| (t.task_id, t)).collect();
    for e in &done.episodes {
        let Some(t) = by_id.remove(&e.task_id) else {
            bail!("a result of task {}, which the chunk does not hold (or holds once)", e.task_id);
        };
        if (t.start, t.goal, t.group) != (e.start, e.goal, e.group) {
            bail!("the result of task {} is of another start, goal or group than the task's", e.task_id);
        }
    }
    Ok(())
}

/// Runs the request's tasks over its hosts into one report.
pub fn evaluate(request: HostsRequest) -> Result<Report> {
    let HostsRequest { spec, set, seed, policy, job, bundle, plan, resume, show_progress, partial } = request;
    if plan.endpoints.is_empty() {
        bail!("--hosts needs at least one endpoint");
    }
    if plan.chunk == 0 {
        bail!("--chunk must be at least 1");
    }
    // The resume check comes before any host is contacted.
    let mut record = RunRecord::start(spec, set, seed, &policy, String::new(), resume)?;
    let job_bytes = serde_json::to_vec(&job)?;
    let bundle_bytes = bundle.as_ref().map(Bundle::encode);
    let t_connect = Instant::now();
    let mut links: Vec<Link> = std::thread::scope(|s| {
        let handles: Vec<_> = plan
            .endpoints
            .iter()
            .map(|ep| s.spawn(|| connect(ep, &plan, &job_bytes, &job.run, bundle_bytes.as_deref())))
            .collect();
        handles.into_iter().map(|h| h.join().expect("a host connection thread")).collect::<Result<Vec<_>>>()
    })?;
    let connect_seconds = t_connect.elapsed().as_secs_f64();
    record.execution = format!(
        "{} hosts, chunks of {}: {}",
        links.len(),
        plan.chunk,
        links.iter().map(|l| format!("{} {}", l.endpoint, l.describe)).collect::<Vec<_>>().join("; ")
    );
    if show_progress {
        eprintln!("{} hosts ready in {connect_seconds:.2}s", links.len());
    }

    let (tx, rx) = mpsc::channel::<Event>();
    let mut watches = Vec::new();
    for (i, link) in links.iter().enumerate() {
        let tx = tx.clone();
        let w = link
            .session
            .liveliness()
            .declare_subscriber(&link.key)
            .callback(move |s| {
                if s.kind() == SampleKind::Delete {
                    let _ = tx.send(Event::Lost { host: i });
                }
            })
            .wait()
            .map_err(|e| anyhow!("{}: watching the host: {e}", link.endpoint))?;
        watches.push(w);
    }

    let chunks: Vec<Vec<TaskSpec>> = record.tasks.chunks(plan.chunk).map(<[TaskSpec]>::to_vec).collect();
    let payloads: Vec<Vec<u8>> = chunks
        .iter()
        .map(|c| serde_json::to_vec(&Chunk { run: job.run.clone(), tasks: c.iter().map(TaskWire::from).collect() }))
        .collect::<Result<_, _>>()?;
    let mut pending: VecDeque<usize> = (0..chunks.len()).collect();
    let mut done = vec![false; chunks.len()];
    let mut chunks_left = chunks.len();
    let mut results: Vec<EpisodeResult> = Vec::with_capacity(record.tasks.len());
    let mut recorded: HashSet<u64> = HashSet::new();
    let (mut worker_restarts, mut lost, mut reasons) = (0usize, 0usize, Vec::<String>::new());
    // Per chunk: its transfer time (round trip less its time at the host) and its time at
    // the host.
    let (mut overheads, mut host_times): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    let line = ProgressLine::new();
    let (mut wins, mut steps) = (0usize, 0u64);
    // Partial reports go to their own thread, off the loop that serves the hosts.
    let writer = PartialWriter::start(partial.clone());
    let already = record.total - record.tasks.len();
    let mut complete = true;

    let lose = |link: &mut Link, pending: &mut VecDeque<usize>, why: String, reasons: &mut Vec<String>| {
        eprintln!("\nhost {} lost: {why}; {} unfinished chunks go to the others", link.endpoint, link.in_flight.len());
        link.alive = false;
        let mut back = std::mem::take(&mut link.in_flight);
        back.sort_unstable();
        for c in back.into_iter().rev() {
            pending.push_front(c);
        }
        reasons.push(format!("{}: {why}", link.endpoint));
    };

    while chunks_left > 0 {
        if runtime::process::termination_requested() {
            complete = false;
            break;
        }
        for (i, link) in links.iter_mut().enumerate().filter(|(_, l)| l.alive) {
            while link.in_flight.len() < link.depth {
                let Some(c) = pending.pop_front() else { break };
                link.in_flight.push(c);
                let (session, key, payload, tx) =
                    (link.session.clone(), format!("{}/chunk", link.key), payloads[c].clone(), tx.clone());
                let deadline = plan.deadline;
                std::thread::spawn(move || {
                    let t0 = Instant::now();
                    let answer = ask(&session, &key, payload, deadline).map_err(|e| match e {
                        AskError::Refused(m) => m,
                        AskError::NoAnswer if t0.elapsed() < deadline => "it went away before it answered".into(),
                        AskError::NoAnswer => format!("no answer within {deadline:?}"),
                    });
                    let _ = tx.send(Event::Done { host: i, chunk: c, answer, round_trip: t0.elapsed() });
                });
            }
        }
        if links.iter().all(|l| !l.alive) {
            writer.finish();
            if let Some(path) = &partial {
                record.report(results.clone(), false, worker_restarts, lost).save(path)?;
            }
            bail!(
                "every host was lost ({}); {} of {} tasks are done{}",
                reasons.join("; "),
                results.len() + already,
                record.total,
                if partial.is_some() { ", and written: `--resume` runs the rest" } else { "" }
            );
        }
        let event = match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(e) => e,
            Err(_) => continue,
        };
        match event {
            Event::Lost { host } if links[host].alive => {
                lose(&mut links[host], &mut pending, "its liveliness token is gone".into(), &mut reasons);
                lost += 1;
            }
            Event::Lost { .. } => {}
            Event::Done { host, chunk, answer, round_trip } => {
                if !links[host].alive || done[chunk] {
                    continue;
                }
                let checked = answer.and_then(|bytes| {
                    let d: ChunkDone = parse("chunk results", &bytes).map_err(|e| e.to_string())?;
                    check_results(&chunks[chunk], &d).map_err(|e| e.to_string())?;
                    Ok(d)
                });
                match checked {
                    Ok(d) => {
                        links[host].in_flight.retain(|&c| c != chunk);
                        done[chunk] = true;
                        chunks_left -= 1;
                        worker_restarts += d.worker_restarts;
                        overheads.push(round_trip.as_secs_f64() - d.seconds);
                        host_times.push(d.seconds);
                        for e in d.episodes {
                            if recorded.insert(e.task_id) {
                                wins += e.success as usize;
                                steps += e.steps as u64;
                                results.push(e);
                            }
                        }
                    }
                    Err(why) => {
                        lose(&mut links[host], &mut pending, why, &mut reasons);
                        lost += 1;
                        continue;
                    }
                }
                if show_progress {
                    let n = results.len() + already;
                    let alive = links.iter().filter(|l| l.alive).count();
                    line.update(
                        "tasks",
                        n,
                        record.total,
                        &format!(
                            "success {:.1}%  {:.0} env steps/s  {alive} hosts{}",
                            100.0 * wins as f64 / results.len().max(1) as f64,
                            steps as f64 / line.elapsed().max(1e-9),
                            if lost > 0 { format!(" ({lost} lost)") } else { String::new() }
                        ),
                    );
                }
                writer.offer(results.len(), record.tasks.len(), || {
                    record.report(results.clone(), false, worker_restarts, lost)
                });
            }
        }
    }
    drop(watches);
    // The last partial write ends before the final report exists.
    writer.finish();
    if show_progress && !overheads.is_empty() {
        let q = |v: &mut Vec<f64>, p: f64| {
            v.sort_by(f64::total_cmp);
            v[((v.len() - 1) as f64 * p).round() as usize] * 1e3
        };
        eprintln!(
            "\n{} chunks; per chunk: transfer (round trip less its time at the host) p50 {:.2} ms, p99 {:.2} ms; time at the host p50 {:.0} ms",
            overheads.len(),
            q(&mut overheads, 0.5),
            q(&mut overheads, 0.99),
            q(&mut host_times, 0.5)
        );
    }
    Ok(record.report(results, complete, worker_restarts, lost))
}

/// A run id unique to this coordinator run.
pub fn new_run_id() -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    format!("{:x}{:x}", std::process::id(), nanos)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chunk_answer_must_be_its_tasks() {
        let task = |id| TaskSpec { task_id: id, start: [1.0, 2.0], goal: [3.0, 4.0], ..Default::default() };
        let result = |id| EpisodeResult {
            task_id: id,
            group: 0,
            start: [1.0, 2.0],
            goal: [3.0, 4.0],
            success: true,
            steps: 5,
            final_distance: 0.1,
            physics_error: false,
            final_position: [3.0, 4.0],
            plan: None,
            position_before_end: None,
        };
        let done = |ids: &[u64]| ChunkDone {
            episodes: ids.iter().map(|&i| result(i)).collect(),
            worker_restarts: 0,
            seconds: 0.0,
        };
        let tasks = [task(1), task(2)];
        assert!(check_results(&tasks, &done(&[1, 2])).is_ok());
        assert!(check_results(&tasks, &done(&[1])).unwrap_err().to_string().contains("1 results for a chunk of 2"));
        assert!(check_results(&tasks, &done(&[2, 1])).is_ok(), "in any order");
        assert!(check_results(&tasks, &done(&[1, 1])).unwrap_err().to_string().contains("holds once"));
        assert!(check_results(&tasks, &done(&[1, 3])).unwrap_err().to_string().contains("task 3"));
        let mut moved = done(&[1, 2]);
        moved.episodes[1].goal = [0.0, 0.0];
        assert!(check_results(&tasks, &moved).is_err());
    }
}
