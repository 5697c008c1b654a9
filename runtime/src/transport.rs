//! The iceoryx2 wiring between the learner and one worker process: two publish-subscribe
//! services of `[u64]` words with a [`StepHeader`] user header (actions one way, observations
//! the other) and two event services that wake the receiver.
//!
//! Service names carry the run's id, so parallel runs never meet; each worker generation gets
//! fresh names, so a restarted worker never reads a message meant for its dead predecessor.
//! All qphil runs share one iceoryx2 domain, file prefix `iox2_qphil_` (the environment
//! variable `QPHIL_IPC_DOMAIN` names another, as the tests do to count their files). A domain
//! keeps one persistent 16-byte node counter in /dev/shm, as every iceoryx2 domain does;
//! everything else of a run is removed when it ends.
//!
//! The learner creates the services and its ports before it spawns the worker; the worker
//! opens them, creates its ports and speaks first (a [`message::HELLO`]), so no sample is sent
//! before its subscriber exists. Sender: `send()` then `notify()`; receiver: "receive; if
//! nothing, rearm the listener, receive again, then block on it" — no wake-up is lost.

use std::time::{Duration, Instant};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use ipc_schemas::{action_words, observation_words, StepHeader};

use crate::RuntimeError;

pub type Ipc = ipc::Service;

/// Identifies one run (one learner process and its workers): `q<pid>t<micros>`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunId(String);

impl RunId {
    /// A fresh id for this process.
    pub fn new() -> RunId {
        let micros = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_micros() % 1_000_000_000_000)
            .unwrap_or(0);
        RunId(format!("q{}t{micros}", std::process::id()))
    }

    /// Reads an id given on a worker's command line.
    pub fn parse(s: &str) -> Result<RunId, RuntimeError> {
        if s.is_empty() || s.len() > 40 || !s.bytes().all(|b| b.is_ascii_alphanumeric()) {
            return Err(RuntimeError::Arguments(format!("bad run id `{s}`: expected 1-40 ASCII letters and digits")));
        }
        Ok(RunId(s.into()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// iceoryx2's configuration for qphil's domain: the default with the domain's file
    /// prefix ([`domain_prefix`]).
    pub fn config(&self) -> Result<Config, RuntimeError> {
        let mut config = Config::default();
        config.global.prefix =
            FileName::new(domain_prefix()?.as_bytes()).map_err(|e| RuntimeError::transport("file prefix", e))?;
        Ok(config)
    }

    fn service(&self, worker: u32, generation: u64, what: &str) -> Result<ServiceName, RuntimeError> {
        let name = format!("qphil/{}/worker{worker}/gen{generation}/{what}", self.0);
        ServiceName::new(&name).map_err(|e| RuntimeError::transport("service name", e))
    }
}

/// The file prefix of qphil's iceoryx2 domain: `iox2_<QPHIL_IPC_DOMAIN>_`, default `iox2_qphil_`.
pub fn domain_prefix() -> Result<String, RuntimeError> {
    let domain = std::env::var("QPHIL_IPC_DOMAIN").unwrap_or_else(|_| "qphil".into());
    if domain.is_empty() || domain.len() > 40 || !domain.bytes().all(|b| b.is_ascii_alphanumeric()) {
        return Err(RuntimeError::Arguments(format!(
            "QPHIL_IPC_DOMAIN `{domain}`: expected 1-40 ASCII letters and digits"
        )));
    }
    Ok(format!("iox2_{domain}_"))
}

impl Default for RunId {
    fn default() -> Self {
        RunId::new()
    }
}

/// A node of the run with iceoryx2's own signal handling off (qphil handles SIGINT/SIGTERM,
/// see [`crate::process::termination_requested`]).
pub fn node(run: &RunId, name: &str) -> Result<Node<Ipc>, RuntimeError> {
    let config = run.config()?;
    let name = NodeName::new(name).map_err(|e| RuntimeError::transport("node name", e))?;
    NodeBuilder::new()
        .config(&config)
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| RuntimeError::transport("create node", e))
}

/// The shape of one worker's batch: fixed for its lifetime.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    pub envs: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl Shape {
    /// The header a message of `kind` between the learner and `worker` must carry.
    pub fn header(&self, kind: u32, worker: u32, generation: u64, seq: u64) -> StepHeader {
        StepHeader {
            kind,
            worker,
            generation,
            seq,
            envs: self.envs as u32,
            obs_dim: self.obs_dim as u32,
            act_dim: self.act_dim as u32,
            _pad: 0,
        }
    }
}

type Words = [u64];

struct Services {
    actions: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, Words, StepHeader>,
    observations: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, Words, StepHeader>,
    actions_ready: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
    observations_ready: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
}

/// How long opening a service the peer is still creating or cleaning up may be retried.
const OPEN_RETRY: Duration = Duration::from_secs(2);

fn services(
    node: &Node<Ipc>,
    run: &RunId,
    worker: u32,
    generation: u64,
    create: bool,
) -> Result<Services, RuntimeError> {
    let pubsub = |what: &str| -> Result<_, RuntimeError> {
        let name = run.service(worker, generation, what)?;
        let builder = || {
            node.service_builder(&name)
                .publish_subscribe::<Words>()
                .user_header::<StepHeader>()
                .max_publishers(1)
                .max_subscribers(1)
                .subscriber_max_buffer_size(2)
                .history_size(0)
                .enable_safe_overflow(true)
        };
        retry(what, || {
            if create {
                builder().create().map_err(|e| format!("{e:?}"))
            } else {
                builder().open().map_err(|e| format!("{e:?}"))
            }
        })
    };
    let event = |what: &str| -> Result<_, RuntimeError> {
        let name = run.service(worker, generation, what)?;
        // One notifier, one listener, one event id (the default, 0). The id range sets the
        // size of the counting bit set every `try_wait` scans in shared memory: iceoryx2's
        // default of 255 made that scan most of a blocking round trip (BENCHMARKS.md).
        let builder = || node.service_builder(&name).event().max_notifiers(1).max_listeners(1).event_id_max_value(1);
        retry(what, || {
            if create {
                builder().create().map_err(|e| format!("{e:?}"))
            } else {
                builder().open().map_err(|e| format!("{e:?}"))
            }
        })
    };
    Ok(Services {
        actions: pubsub("actions")?,
        observations: pubsub("observations")?,
        actions_ready: event("actions-ready")?,
        observations_ready: event("observations-ready")?,
    })
}

/// Retries `f` while it fails, for up to [`OPEN_RETRY`] (a peer may still be creating the
/// service, or cleaning up a dead node).
fn retry<T>(what: &str, mut f: impl FnMut() -> Result<T, String>) -> Result<T, RuntimeError> {
    let t0 = Instant::now();
    loop {
        match f() {
            Ok(v) => return Ok(v),
            Err(e) if t0.elapsed() > OPEN_RETRY => {
                return Err(RuntimeError::Transport(format!("service `{what}`: {e}")))
            }
            Err(_) => std::thread::sleep(Duration::from_millis(2)),
        }
    }
}

/// A received message: header and payload words, read in place in shared memory.
pub struct Message(Sample<Ipc, Words, StepHeader>);

impl Message {
    pub fn header(&self) -> &StepHeader {
        self.0.user_header()
    }
    pub fn words(&self) -> &[u64] {
        self.0.payload()
    }
}

/// A message being written in place in shared memory; [`Outbox::send`] publishes it.
pub struct Outgoing(SampleMut<Ipc, Words, StepHeader>);

impl Outgoing {
    pub fn words(&mut self) -> &mut [u64] {
        self.0.payload_mut()
    }
    /// Replaces the header the port wrote (tests use it to forge bad messages).
    pub fn set_header(&mut self, header: StepHeader) {
        *self.0.user_header_mut() = header;
    }
}

/// One direction's sending half: a publisher and the notifier that wakes the peer.
struct Outbox {
    publisher: Publisher<Ipc, Words, StepHeader>,
    notifier: Notifier<Ipc>,
    words: usize,
}

impl Outbox {
    fn loan(&self, header: StepHeader) -> Result<Outgoing, RuntimeError> {
        let mut sample = self.publisher.loan_slice(self.words).map_err(|e| RuntimeError::transport("loan", e))?;
        *sample.user_header_mut() = header;
        Ok(Outgoing(sample))
    }
    fn send(&self, out: Outgoing) -> Result<(), RuntimeError> {
        out.0.send().map_err(|e| RuntimeError::transport("send", e))?;
        self.notifier.notify().map_err(|e| RuntimeError::transport("notify", e))?;
        Ok(())
    }
}

/// One direction's receiving half.
struct Inbox {
    subscriber: Subscriber<Ipc, Words, StepHeader>,
    listener: Listener<Ipc>,
    /// How long [`Inbox::wait`] polls shared memory before it blocks on the listener.
    spin: Duration,
}

impl Inbox {
    fn receive(&self) -> Result<Option<Message>, RuntimeError> {
        Ok(self.subscriber.receive().map_err(|e| RuntimeError::transport("receive", e))?.map(Message))
    }
    /// Waits up to `timeout` for a message: polls for up to `spin`, then blocks on the
    /// listener (a wake-up across the two vCPUs here costs 30-90 us; an answer that comes
    /// within the spin costs none). Returns `None` at the timeout, when a signal
    /// interrupts the wait (the caller checks its flag), or after a left-over wake-up.
    fn wait(&self, timeout: Duration) -> Result<Option<Message>, RuntimeError> {
        if let Some(m) = self.receive()? {
            return Ok(Some(m));
        }
        if !self.spin.is_zero() {
            let t0 = Instant::now();
            while t0.elapsed() < self.spin {
                if let Some(m) = self.receive()? {
                    return Ok(Some(m));
                }
                std::hint::spin_loop();
            }
        }
        // Rearm, look once more, then block on the listener's descriptor. iceoryx2's own
        // `timed_wait` switches the listener's socket between blocking and non-blocking modes
        // and sets its timeout on every call (4 `fcntl` and a `setsockopt` beside the
        // `recvfrom`s); polling the descriptor costs a `ppoll`, and the rearm the
        // `recvfrom`s (BENCHMARKS.md, the runtime's blocking path).
        self.rearm_wakeup()?;
        if let Some(m) = self.receive()? {
            return Ok(Some(m));
        }
        let mut fds = [crate::process::watch(self.fd())];
        crate::process::poll_readable(&mut fds, timeout)?;
        self.receive()
    }
    /// Clears the listener's pending wake-ups, so that the next notification makes its
    /// descriptor readable. Call it before every block on the descriptor, then `receive`
    /// once more: a message whose wake-up it cleared is there by then.
    ///
    /// Why before, not after a wake-up: a notifier sends a datagram only when the listener's
    /// state in shared memory is not "notified" yet. Should that state ever read "notified"
    /// with the socket empty, every notification is skipped until the next clear, and a
    /// listener that only cleared after its descriptor polled readable would sleep to its
    /// timeout on every wait, for good. A clear before each block ends that state before it
    /// can cost a wait, at the same syscalls. (How such a state would arise is not known:
    /// each clear reads one datagram, and no interleaving of one notifier and one listener
    /// was found that leaves it; BENCHMARKS.md, "A stalled wait".) A signal that interrupts
    /// the clear leaves wake-ups pending, which only makes the next poll return at once.
    fn rearm_wakeup(&self) -> Result<(), RuntimeError> {
        match self.listener.try_wait(|_| {}) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(RuntimeError::transport("wait", e)),
        }
    }
    fn fd(&self) -> i32 {
        // SAFETY: the descriptor stays owned by the listener; it is only polled.
        unsafe { self.listener.file_descriptor().native_handle() }
    }
}

/// One end of the channel between the learner and one worker generation: the learner's end
/// sends action messages and receives observation messages, the worker's end the other way
/// round.
pub struct Port {
    _services: Services,
    outbox: Outbox,
    inbox: Inbox,
    pub worker: u32,
    pub generation: u64,
    pub shape: Shape,
}

impl Port {
    /// The learner's end: creates the services of `worker`'s `generation` and the learner's
    /// ports, before the worker process is spawned.
    pub fn learner(
        node: &Node<Ipc>,
        run: &RunId,
        worker: u32,
        generation: u64,
        shape: Shape,
        spin: Duration,
    ) -> Result<Port, RuntimeError> {
        Port::new(node, run, worker, generation, shape, spin, true)
    }

    /// The worker's end: opens the services the learner created and creates its ports.
    pub fn worker(
        node: &Node<Ipc>,
        run: &RunId,
        worker: u32,
        generation: u64,
        shape: Shape,
        spin: Duration,
    ) -> Result<Port, RuntimeError> {
        Port::new(node, run, worker, generation, shape, spin, false)
    }

    /// The receiving ports are made before the sending ones.
    fn new(
        node: &Node<Ipc>,
        run: &RunId,
        worker: u32,
        generation: u64,
        shape: Shape,
        spin: Duration,
        learner: bool,
    ) -> Result<Port, RuntimeError> {
        let s = services(node, run, worker, generation, learner)?;
        let (out_data, out_event, in_data, in_event, words) = if learner {
            (
                &s.actions,
                &s.actions_ready,
                &s.observations,
                &s.observations_ready,
                action_words(shape.envs, shape.act_dim),
            )
        } else {
            (
                &s.observations,
                &s.observations_ready,
                &s.actions,
                &s.actions_ready,
                observation_words(shape.envs, shape.obs_dim),
            )
        };
        let subscriber = in_data.subscriber_builder().create().map_err(|e| RuntimeError::transport("subscriber", e))?;
        let listener = in_event.listener_builder().create().map_err(|e| RuntimeError::transport("listener", e))?;
        let publisher = out_data
            .publisher_builder()
            .initial_max_slice_len(words)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| RuntimeError::transport("publisher", e))?;
        let notifier = out_event.notifier_builder().create().map_err(|e| RuntimeError::transport("notifier", e))?;
        Ok(Port {
            outbox: Outbox { publisher, notifier, words },
            inbox: Inbox { subscriber, listener, spin },
            _services: s,
            worker,
            generation,
            shape,
        })
    }

    /// A message of `kind` with sequence number `seq`, to fill in place (the learner sends
    /// ACTIONS; the worker HELLO, then OBSERVATIONS).
    pub fn loan(&self, kind: u32, seq: u64) -> Result<Outgoing, RuntimeError> {
        self.outbox.loan(self.shape.header(kind, self.worker, self.generation, seq))
    }
    pub fn send(&self, out: Outgoing) -> Result<(), RuntimeError> {
        self.outbox.send(out)
    }
    /// The next message from the other end, if one has arrived (does not block).
    pub fn receive(&self) -> Result<Option<Message>, RuntimeError> {
        self.inbox.receive()
    }
    /// Waits up to `timeout` for the next message from the other end.
    pub fn wait(&self, timeout: Duration) -> Result<Option<Message>, RuntimeError> {
        self.inbox.wait(timeout)
    }
    /// Clears the listener's pending wake-ups: call it before blocking on [`Port::wakeup_fd`],
    /// then [`Port::receive`] once more, else a notification can be missed (`Inbox::rearm_wakeup`).
    pub fn rearm_wakeup(&self) -> Result<(), RuntimeError> {
        self.inbox.rearm_wakeup()
    }
    /// The descriptor that becomes readable when the other end notifies (after a
    /// [`Port::rearm_wakeup`]).
    pub fn wakeup_fd(&self) -> i32 {
        self.inbox.fd()
    }
}
