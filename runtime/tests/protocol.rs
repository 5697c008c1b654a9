//! The worker's side of the protocol inside one process (a worker thread): it says hello,
//! answers well-formed action messages in lockstep, and refuses a malformed one (wrong
//! dimensions, stale generation, unknown command) with an error naming the field. Two runs
//! side by side do not meet.

use std::time::Duration;

use ipc_schemas::{command, message, ActionsMut, EnvStatus, Observations};
use runtime::transport::{node, Port};
use runtime::{serve, RunId, RuntimeError, Shape, WorkerArgs};

const SHAPE: Shape = Shape { envs: 2, obs_dim: 3, act_dim: 2 };
const WAIT: Duration = Duration::from_secs(5);

/// A worker thread whose step echoes each env's first action into its observation row.
fn start_worker(run: &RunId) -> std::thread::JoinHandle<Result<runtime::ServeEnd, RuntimeError>> {
    let args = WorkerArgs { run: run.clone(), worker: 0, generation: 1, envs: SHAPE.envs, learner_pid: 0, spin_us: 0 };
    std::thread::spawn(move || {
        serve(&args, SHAPE, |msg, out| {
            for i in 0..SHAPE.envs {
                let a = msg.map(|m| m.actions[i * SHAPE.act_dim]).unwrap_or(-1.0);
                out.obs[i * SHAPE.obs_dim..(i + 1) * SHAPE.obs_dim].fill(a);
                out.statuses[i] = EnvStatus { task_id: i as u64, steps: 1, ..Default::default() };
            }
        })
    })
}

fn send(port: &Port, seq: u64, edit: impl FnOnce(&mut ipc_schemas::StepHeader, &mut ActionsMut)) {
    let mut out = port.loan(message::ACTIONS, seq).unwrap();
    let mut header = SHAPE.header(message::ACTIONS, 0, 1, seq);
    {
        let mut v = ActionsMut::view(out.words(), SHAPE.envs, SHAPE.act_dim).unwrap();
        v.commands.iter_mut().for_each(|c| c.kind = command::STEP);
        v.actions[0] = 0.25;
        v.actions[2] = 0.75;
        edit(&mut header, &mut v);
    }
    out.set_header(header);
    port.send(out).unwrap();
}

fn learner(run: &RunId) -> (iceoryx2::prelude::Node<runtime::transport::Ipc>, Port) {
    let node = node(run, "learner").unwrap();
    let port = Port::learner(&node, run, 0, 1, SHAPE, Duration::ZERO).unwrap();
    (node, port)
}

fn expect_error(edit: impl FnOnce(&mut ipc_schemas::StepHeader, &mut ActionsMut), wanted: &str) {
    let run = RunId::new();
    let (_node, port) = learner(&run);
    let worker = start_worker(&run);
    let hello = port.wait(WAIT).unwrap().expect("hello");
    assert_eq!(hello.header().kind, message::HELLO);
    drop(hello);
    // One good step first: lockstep answers echo the actions.
    send(&port, 1, |_, _| {});
    let reply = port.wait(WAIT).unwrap().expect("reply");
    reply.header().check(&SHAPE.header(message::OBSERVATIONS, 0, 1, 1)).unwrap();
    let v = Observations::view(reply.words(), SHAPE.envs, SHAPE.obs_dim).unwrap();
    assert_eq!(v.obs, &[0.25, 0.25, 0.25, 0.75, 0.75, 0.75]);
    drop(reply);
    send(&port, 2, edit);
    let err = worker.join().unwrap().expect_err("the worker refuses the message").to_string();
    assert!(err.contains(wanted), "`{err}` should name `{wanted}`");
}

#[test]
fn wrong_dimensions_are_refused() {
    expect_error(|h, _| h.obs_dim = 29, "field `obs_dim` is 29, expected 3");
}

#[test]
fn a_stale_generation_is_refused() {
    expect_error(|h, _| h.generation = 0, "field `generation` is 0, expected 1");
}

#[test]
fn an_out_of_order_message_is_refused() {
    expect_error(|h, _| h.seq = 7, "field `seq` is 7, expected 2");
}

#[test]
fn an_unknown_command_is_refused() {
    expect_error(|_, v| v.commands[1].kind = 42, "env 1: unknown command kind 42");
}

#[test]
fn run_ids_differ() {
    let a = RunId::new();
    std::thread::sleep(Duration::from_micros(2));
    assert_ne!(a, RunId::new());
    assert!(RunId::parse("a/b").is_err());
}

/// A second process of the same run (a stale worker that survived, or a stray one) cannot
/// attach to a worker's channel: each direction takes one publisher and one subscriber, and
/// the live learner and worker hold them.
#[test]
fn a_second_worker_cannot_join_a_live_channel() {
    let run = RunId::new();
    let (node_a, port) = learner(&run);
    let worker = start_worker(&run);
    assert_eq!(port.wait(WAIT).unwrap().expect("hello").header().kind, message::HELLO);
    let intruder = Port::worker(&node_a, &run, 0, 1, SHAPE, Duration::ZERO);
    let err = intruder.err().expect("a second worker port is refused").to_string();
    assert!(err.contains("publisher") || err.contains("subscriber") || err.contains("Exceeds"), "{err}");
    // The live pair still works, and a bad message ends the worker.
    send(&port, 1, |_, _| {});
    port.wait(WAIT).unwrap().expect("reply");
    send(&port, 2, |h, _| h.obs_dim = 29);
    assert!(worker.join().unwrap().is_err());
}

/// A worker of an earlier generation reaches nothing of the new one: every generation has
/// its own services, and the old ones are gone once its learner port is.
#[test]
fn a_stale_generation_finds_no_channel() {
    let run = RunId::new();
    let node = node(&run, "learner").unwrap();
    let old = Port::learner(&node, &run, 0, 1, SHAPE, Duration::ZERO).unwrap();
    drop(old);
    let _new = Port::learner(&node, &run, 0, 2, SHAPE, Duration::ZERO).unwrap();
    let t0 = std::time::Instant::now();
    let err = Port::worker(&node, &run, 0, 1, SHAPE, Duration::ZERO).err().expect("generation 1 is gone").to_string();
    assert!(err.contains("service"), "{err}");
    assert!(t0.elapsed() < Duration::from_secs(10));
    // The new generation's channel is there.
    Port::worker(&node, &run, 0, 2, SHAPE, Duration::ZERO).expect("generation 2 opens");
}

/// A listener whose state reads "notified" with its socket empty (the notifier then skips
/// the datagrams that would wake it) costs no wait. The test makes that state by taking the
/// hello's datagram off the socket behind the listener's back; the next wait rearms the
/// listener before it blocks, so the answer 300 ms later wakes it. Without that rearm the
/// wait slept to its timeout (and every later one would).
#[test]
fn a_skipped_wake_up_does_not_stall_the_next_wait() {
    let run = RunId::new();
    let (_node, port) = learner(&run);
    let args = WorkerArgs { run: run.clone(), worker: 0, generation: 1, envs: SHAPE.envs, learner_pid: 0, spin_us: 0 };
    let worker = std::thread::spawn(move || {
        serve(&args, SHAPE, |msg, out| {
            if msg.is_some() {
                std::thread::sleep(Duration::from_millis(300));
            }
            out.obs.fill(1.0);
        })
    });
    let fd = port.wakeup_fd();
    let mut fds = [libc::pollfd { fd, events: libc::POLLIN, revents: 0 }];
    // SAFETY: plain syscalls on the listener's descriptor and a local buffer.
    assert_eq!(unsafe { libc::poll(fds.as_mut_ptr(), 1, 5_000) }, 1, "the hello's wake-up");
    let mut buf = [0u8; 64];
    let n = unsafe { libc::recv(fd, buf.as_mut_ptr().cast(), buf.len(), libc::MSG_DONTWAIT) };
    assert!(n > 0, "the hello's datagram");
    assert_eq!(port.wait(WAIT).unwrap().expect("hello").header().kind, message::HELLO);
    send(&port, 1, |_, _| {});
    let t0 = std::time::Instant::now();
    let reply = port.wait(Duration::from_secs(20)).unwrap().expect("the answer");
    assert!(t0.elapsed() < Duration::from_secs(10), "the wait slept to its timeout: {:?}", t0.elapsed());
    reply.header().check(&SHAPE.header(message::OBSERVATIONS, 0, 1, 1)).unwrap();
    drop(reply);
    send(&port, 2, |h, _| h.obs_dim = 29);
    assert!(worker.join().unwrap().is_err());
}
