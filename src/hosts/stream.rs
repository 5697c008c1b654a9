//! One run's episodes on a host: a single rollout through the local runtime
//! ([`crate::eval::evaluate_feed`]) that lives as long as the run and takes each chunk's
//! tasks as they arrive, so the host's envs, threads and worker processes stay busy across
//! chunks (no start-up per chunk, no idle tail at each chunk's end). Each chunk is answered
//! as soon as its last episode ends.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Instant;

use ipc_schemas::TaskSpec;
use sim_workers::EnvSpec;
use zenoh::query::Query;
use zenoh::Wait;

use super::ChunkDone;
use crate::agents::AgentRun;
use crate::eval::{evaluate_feed, EpisodeResult, Execution, ExpertPolicy, Recorded};

/// What a host runs for a run: the env, where, and the policy.
pub struct RunSpec {
    pub run: String,
    pub spec: Arc<EnvSpec>,
    pub execution: Execution,
    /// None: the scripted expert.
    pub agent: Option<Arc<dyn learner::agents::TrainedAgent>>,
    pub seed: u64,
}

/// A chunk waiting for its episodes.
struct Waiting {
    query: Query,
    arrived: Instant,
    left: usize,
    episodes: Vec<EpisodeResult>,
}

/// The chunks in progress and which chunk each task belongs to.
#[derive(Default)]
struct Book {
    next: u64,
    chunks: HashMap<u64, Waiting>,
    chunk_of: HashMap<u64, u64>,
    /// Worker restarts so far, and those already reported in an answer.
    restarts: Arc<AtomicUsize>,
    reported: usize,
}

impl Book {
    /// Records a finished episode; answers its chunk if it was the last.
    fn finished(&mut self, result: EpisodeResult) {
        let Some(c) = self.chunk_of.remove(&result.task_id) else { return };
        let Some(w) = self.chunks.get_mut(&c) else { return };
        w.episodes.push(result);
        w.left -= 1;
        if w.left > 0 {
            return;
        }
        let mut w = self.chunks.remove(&c).expect("the chunk is waiting");
        w.episodes.sort_by_key(|e| e.task_id);
        let restarts = self.restarts.load(Ordering::Relaxed);
        let done = ChunkDone {
            episodes: std::mem::take(&mut w.episodes),
            worker_restarts: restarts - self.reported,
            seconds: w.arrived.elapsed().as_secs_f64(),
        };
        self.reported = restarts;
        let bytes = serde_json::to_vec(&done).expect("results serialise");
        if let Err(e) = w.query.reply(w.query.key_expr().clone(), bytes).wait() {
            eprintln!("warning: answering a chunk: {e}");
        }
    }

    /// Answers every waiting chunk with `error`.
    fn fail(&mut self, error: &str) {
        for (_, w) in self.chunks.drain() {
            let _ = w.query.reply_err(error.to_string()).wait();
        }
        self.chunk_of.clear();
    }
}

/// The run's chunks as the runtime's task feed.
struct Chunks {
    arrivals: mpsc::Receiver<(Query, Vec<TaskSpec>)>,
    book: Arc<Mutex<Book>>,
    closed: bool,
}

impl runtime::TaskFeed for Chunks {
    fn poll(&mut self) -> Vec<TaskSpec> {
        let mut tasks = Vec::new();
        loop {
            match self.arrivals.try_recv() {
                Ok((query, chunk)) => {
                    let mut book = self.book.lock().unwrap();
                    let c = book.next;
                    book.next += 1;
                    if chunk.is_empty() {
                        let done = ChunkDone { episodes: Vec::new(), worker_restarts: 0, seconds: 0.0 };
                        let _ = query.reply(query.key_expr().clone(), serde_json::to_vec(&done).unwrap()).wait();
                        continue;
                    }
                    // A task id already in flight on this host is refused (the runtime
                    // would end the run on it).
                    if let Some(t) = chunk.iter().find(|t| book.chunk_of.contains_key(&t.task_id)) {
                        let _ = query.reply_err(format!("task {} is already running on this host", t.task_id)).wait();
                        continue;
                    }
                    for t in &chunk {
                        book.chunk_of.insert(t.task_id, c);
                    }
                    let w = Waiting { query, arrived: Instant::now(), left: chunk.len(), episodes: Vec::new() };
                    book.chunks.insert(c, w);
                    tasks.extend(chunk);
                }
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) => {
                    self.closed = true;
                    break;
                }
            }
        }
        tasks
    }
    fn closed(&self) -> bool {
        self.closed
    }
}

/// A run's rollout on its own thread; dropping it closes the feed (the episodes already
/// fed finish, then the rollout ends).
pub struct RunStream {
    arrivals: mpsc::Sender<(Query, Vec<TaskSpec>)>,
    /// Why the rollout ended early, if it did.
    error: Arc<Mutex<Option<String>>>,
}

impl RunStream {
    pub fn start(run: RunSpec) -> RunStream {
        let (arrivals, rx) = mpsc::channel();
        let error: Arc<Mutex<Option<String>>> = Arc::default();
        let failed = error.clone();
        std::thread::spawn(move || {
            let book: Arc<Mutex<Book>> = Arc::default();
            let restarts = book.lock().unwrap().restarts.clone();
            let mut feed = Chunks { arrivals: rx, book: book.clone(), closed: false };
            let tick = |p: &runtime::RunProgress| restarts.store(p.restarts, Ordering::Relaxed);
            // Each finished episode (with its plan, for an agent) goes to the book.
            let answer = |agent: Option<Arc<AgentRun>>| {
                let book = book.clone();
                move |mut r: EpisodeResult| {
                    if let Some(a) = &agent {
                        a.take_extras(&mut r);
                    }
                    book.lock().unwrap().finished(r);
                }
            };
            let ran = match run.agent.clone() {
                None => {
                    let make = |s: &EnvSpec, n| Recorded::new(ExpertPolicy::new(s, n), answer(None));
                    evaluate_feed(run.spec.clone(), &mut feed, &run.execution, make, false, &tick)
                }
                Some(a) => {
                    let a = Arc::new(AgentRun::new(a, run.seed));
                    let make = |_: &EnvSpec, n| Recorded::new(a.controller(n), answer(Some(a.clone())));
                    evaluate_feed(run.spec.clone(), &mut feed, &run.execution, make, false, &tick)
                }
            };
            let why = match ran {
                Ok(r) if r.complete => return,
                Ok(_) => "the host was stopped".to_string(),
                Err(e) => format!("the host's runtime failed: {e:#}"),
            };
            eprintln!("run {}: {why}", run.run);
            *failed.lock().unwrap() = Some(why.clone());
            book.lock().unwrap().fail(&why);
            // Chunks that arrive from now on are refused by `send`.
            drop(feed);
        });
        RunStream { arrivals, error }
    }

    /// Hands a chunk to the rollout; its answer goes to `query`. Fails (with the query back)
    /// when the rollout has ended.
    pub fn send(&self, query: Query, tasks: Vec<TaskSpec>) -> Result<(), Box<(Query, String)>> {
        self.arrivals.send((query, tasks)).map_err(|e| {
            let why = self.error.lock().unwrap().clone().unwrap_or_else(|| "the run's rollout has ended".into());
            Box::new((e.0 .0, why))
        })
    }
}
