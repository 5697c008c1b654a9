//! `qphil bench ipc`: learner <-> worker round trips of one worker process with a trivial
//! env step (every observation value set from the env's first action value, statuses written),
//! through iceoryx2 (the runtime's transport: loaned shared-memory samples and events), once
//! blocking on the event at once and once polling shared memory for `spin` first (the
//! runtime's default), and, beside them, through a Unix stream socket carrying the same
//! messages (header and payload words copied into the socket and out), validated the same
//! way, with blocking reads.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::{Duration, Instant};

use ipc_schemas::{
    action_words, command, message, observation_words, status, Actions, ActionsMut, EnvStatus, Observations,
    ObservationsMut, StepHeader,
};
use runtime::process::WorkerProcess;
use runtime::transport::{node, Port};
use runtime::{RunId, Shape, WorkerArgs, WorkerCommand};
use serde::Serialize;

/// The ant's dimensions: the messages have the sizes of an antmaze batch.
pub const OBS_DIM: usize = 29;
pub const ACT_DIM: usize = 8;

/// Round-trip statistics, microseconds.
#[derive(Debug, Serialize)]
pub struct RoundTrips {
    pub round_trips: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub mean_us: f64,
    /// Mean round trip divided by the env count: the transport's cost per env step.
    pub per_env_step_us: f64,
}

#[derive(Debug, Serialize)]
pub struct IpcBench {
    pub envs: usize,
    /// Bytes per action message / per observation message payload.
    pub action_bytes: usize,
    pub observation_bytes: usize,
    /// The poll-before-block time of `iceoryx2_spin`, microseconds.
    pub spin_us: u64,
    /// The logical CPUs the learner and the echo worker were pinned to, if any.
    pub pinned: Option<[usize; 2]>,
    pub iceoryx2_blocking: RoundTrips,
    pub iceoryx2_spin: RoundTrips,
    pub unix_socket: RoundTrips,
}

fn stats(mut us: Vec<f64>, envs: usize) -> RoundTrips {
    let mean = us.iter().sum::<f64>() / us.len() as f64;
    us.sort_by(f64::total_cmp);
    let q = |p: f64| us[((us.len() as f64 * p) as usize).min(us.len() - 1)];
    RoundTrips {
        round_trips: us.len(),
        p50_us: q(0.5),
        p99_us: q(0.99),
        p999_us: q(0.999),
        mean_us: mean,
        per_env_step_us: mean / envs as f64,
    }
}

/// The trivial env step of the echo worker.
fn echo_step(msg: Option<&Actions>, out: &mut ObservationsMut, shape: Shape) {
    for i in 0..shape.envs {
        let a0 = msg.map(|m| m.actions[i * shape.act_dim]).unwrap_or(0.0);
        out.obs[i * shape.obs_dim..(i + 1) * shape.obs_dim].fill(a0);
        let steps = msg.map(|m| (m.commands[i].kind == command::STEP) as u32).unwrap_or(0);
        out.statuses[i] = EnvStatus { task_id: i as u64, steps, flags: status::ACTIVE, goal_distance: a0, _pad: 0 };
    }
}

/// The learner's trivial policy: writes every action value, reads every observation value.
fn fill_actions(msg: &mut ActionsMut, k: usize) {
    for c in msg.commands.iter_mut() {
        c.kind = command::STEP;
    }
    for (j, a) in msg.actions.iter_mut().enumerate() {
        *a = ((k + j) % 7) as f32 * 0.1;
    }
}

fn read_observations(view: &Observations, k: usize, shape: Shape) -> Result<(), String> {
    let want = (k % 7) as f32 * 0.1;
    let sum: f32 = view.obs.iter().sum();
    let expect: f32 = (0..shape.envs).map(|i| ((k + i * shape.act_dim) % 7) as f32 * 0.1 * shape.obs_dim as f32).sum();
    if (sum - expect).abs() > 1e-3 * expect.abs().max(1.0) || view.statuses[0].goal_distance != want {
        return Err(format!("round trip {k}: observations do not echo the actions"));
    }
    Ok(())
}

fn echo_command(transport: &str, extra: &[&str], worker_cpu: Option<usize>) -> Result<WorkerCommand, String> {
    let program = std::env::current_exe().map_err(|e| e.to_string())?;
    let mut args = vec!["ipc-echo-worker".to_string(), "--transport".into(), transport.into()];
    args.extend(extra.iter().map(|s| s.to_string()));
    if let Some(cpu) = worker_cpu {
        args.extend(["--cpu".to_string(), cpu.to_string()]);
    }
    Ok(WorkerCommand { program, args })
}

/// Round trips through iceoryx2 with one echo worker process of `envs` envs.
pub fn iceoryx2_round_trips(
    envs: usize,
    warmup: usize,
    n: usize,
    spin: Duration,
    worker_cpu: Option<usize>,
) -> Result<RoundTrips, String> {
    let shape = Shape { envs, obs_dim: OBS_DIM, act_dim: ACT_DIM };
    let run = RunId::new();
    let node = node(&run, "bench").map_err(|e| e.to_string())?;
    let port = Port::learner(&node, &run, 0, 1, shape, spin).map_err(|e| e.to_string())?;
    let args = WorkerArgs {
        run: run.clone(),
        worker: 0,
        generation: 1,
        envs,
        learner_pid: std::process::id(),
        spin_us: spin.as_micros() as u64,
    };
    let mut worker = WorkerProcess::spawn(&echo_command("iceoryx2", &[], worker_cpu)?, &args.to_args())
        .map_err(|e| e.to_string())?;
    let timeout = Duration::from_secs(10);
    let hello = port.wait(timeout).map_err(|e| e.to_string())?.ok_or("the echo worker did not say hello")?;
    hello.header().check(&shape.header(message::HELLO, 0, 1, 0)).map_err(|e| e.to_string())?;
    drop(hello);
    let mut us = Vec::with_capacity(n);
    for k in 0..warmup + n {
        let seq = k as u64 + 1;
        let t0 = Instant::now();
        let mut out = port.loan(message::ACTIONS, seq).map_err(|e| e.to_string())?;
        fill_actions(&mut ActionsMut::view(out.words(), envs, ACT_DIM).map_err(|e| e.to_string())?, k);
        port.send(out).map_err(|e| e.to_string())?;
        let msg = loop {
            match port.wait(timeout).map_err(|e| e.to_string())? {
                Some(m) => break m,
                None if worker.try_exit().is_some() => return Err("the echo worker died".into()),
                None => {}
            }
        };
        msg.header().check(&shape.header(message::OBSERVATIONS, 0, 1, seq)).map_err(|e| e.to_string())?;
        read_observations(&Observations::view(msg.words(), envs, OBS_DIM).map_err(|e| e.to_string())?, k, shape)?;
        drop(msg);
        if k >= warmup {
            us.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    worker.terminate(Duration::from_secs(1));
    drop(port);
    node.try_cleanup_dead_nodes();
    Ok(stats(us, envs))
}

const HEADER_WORDS: usize = std::mem::size_of::<StepHeader>() / 8;

fn header_to_words(h: &StepHeader, words: &mut [u64]) {
    // SAFETY: StepHeader is repr(C), 40 bytes of integers.
    let bytes: &[u8] = unsafe { std::slice::from_raw_parts(h as *const StepHeader as *const u8, HEADER_WORDS * 8) };
    for (w, b) in words.iter_mut().zip(bytes.chunks_exact(8)) {
        *w = u64::from_ne_bytes(b.try_into().unwrap());
    }
}

fn header_of_words(words: &[u64]) -> StepHeader {
    let mut h = StepHeader::default();
    // SAFETY: as above; every bit pattern is a valid StepHeader.
    let bytes: &mut [u8] =
        unsafe { std::slice::from_raw_parts_mut(&mut h as *mut StepHeader as *mut u8, HEADER_WORDS * 8) };
    for (b, w) in bytes.chunks_exact_mut(8).zip(words) {
        b.copy_from_slice(&w.to_ne_bytes());
    }
    h
}

fn as_bytes(words: &[u64]) -> &[u8] {
    // SAFETY: u64 to bytes.
    unsafe { std::slice::from_raw_parts(words.as_ptr() as *const u8, words.len() * 8) }
}

fn as_bytes_mut(words: &mut [u64]) -> &mut [u8] {
    // SAFETY: any bytes are valid u64s.
    unsafe { std::slice::from_raw_parts_mut(words.as_mut_ptr() as *mut u8, words.len() * 8) }
}

/// The same round trips through a Unix stream socket.
pub fn unix_round_trips(envs: usize, warmup: usize, n: usize, worker_cpu: Option<usize>) -> Result<RoundTrips, String> {
    let shape = Shape { envs, obs_dim: OBS_DIM, act_dim: ACT_DIM };
    let path = std::env::temp_dir().join(format!("qphil-bench-ipc-{}-{envs}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let args =
        WorkerArgs { run: RunId::new(), worker: 0, generation: 1, envs, learner_pid: std::process::id(), spin_us: 0 };
    let socket = path.display().to_string();
    let mut worker = WorkerProcess::spawn(&echo_command("unix", &["--socket", &socket], worker_cpu)?, &args.to_args())
        .map_err(|e| e.to_string())?;
    let (mut stream, _) = listener.accept().map_err(|e| e.to_string())?;
    let _ = std::fs::remove_file(&path);
    let mut send = vec![0u64; HEADER_WORDS + action_words(envs, ACT_DIM)];
    let mut recv = vec![0u64; HEADER_WORDS + observation_words(envs, OBS_DIM)];
    stream.read_exact(as_bytes_mut(&mut recv)).map_err(|e| format!("hello: {e}"))?;
    header_of_words(&recv).check(&shape.header(message::HELLO, 0, 1, 0)).map_err(|e| e.to_string())?;
    let mut us = Vec::with_capacity(n);
    for k in 0..warmup + n {
        let seq = k as u64 + 1;
        let t0 = Instant::now();
        header_to_words(&shape.header(message::ACTIONS, 0, 1, seq), &mut send[..HEADER_WORDS]);
        fill_actions(&mut ActionsMut::view(&mut send[HEADER_WORDS..], envs, ACT_DIM).map_err(|e| e.to_string())?, k);
        stream.write_all(as_bytes(&send)).map_err(|e| e.to_string())?;
        stream.read_exact(as_bytes_mut(&mut recv)).map_err(|e| e.to_string())?;
        header_of_words(&recv).check(&shape.header(message::OBSERVATIONS, 0, 1, seq)).map_err(|e| e.to_string())?;
        read_observations(
            &Observations::view(&recv[HEADER_WORDS..], envs, OBS_DIM).map_err(|e| e.to_string())?,
            k,
            shape,
        )?;
        if k >= warmup {
            us.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    drop(stream);
    worker.terminate(Duration::from_secs(1));
    Ok(stats(us, envs))
}

/// The three rows at `envs` envs, one after the other.
/// All three rows for `envs` envs. With `pin = [learner, worker]` the learner's thread and the
/// echo worker are pinned to those logical CPUs (the same one or two apart).
pub fn ipc(envs: usize, round_trips: usize, spin: Duration, pin: Option<[usize; 2]>) -> Result<IpcBench, String> {
    let warmup = (round_trips / 10).max(50);
    if let Some([learner, _]) = pin {
        runtime::process::pin_to_cpu(learner).map_err(|e| e.to_string())?;
    }
    let worker_cpu = pin.map(|[_, w]| w);
    Ok(IpcBench {
        envs,
        action_bytes: action_words(envs, ACT_DIM) * 8,
        observation_bytes: observation_words(envs, OBS_DIM) * 8,
        spin_us: spin.as_micros() as u64,
        pinned: pin,
        iceoryx2_blocking: iceoryx2_round_trips(envs, warmup, round_trips, Duration::ZERO, worker_cpu)?,
        iceoryx2_spin: iceoryx2_round_trips(envs, warmup, round_trips, spin, worker_cpu)?,
        unix_socket: unix_round_trips(envs, warmup, round_trips, worker_cpu)?,
    })
}

/// The echo worker process (`qphil ipc-echo-worker`): `--transport iceoryx2|unix
/// [--socket PATH]` and the runtime's arguments. Returns the exit code.
pub fn echo_worker(args: &[String]) -> i32 {
    let run = || -> Result<(), String> {
        let (wargs, rest) = WorkerArgs::take(args).map_err(|e| e.to_string())?;
        let shape = Shape { envs: wargs.envs, obs_dim: OBS_DIM, act_dim: ACT_DIM };
        let flag = |name: &str| rest.iter().position(|a| a == name).and_then(|i| rest.get(i + 1)).cloned();
        if let Some(cpu) = flag("--cpu") {
            let cpu: usize = cpu.parse().map_err(|_| format!("--cpu must be a CPU number, got `{cpu}`"))?;
            runtime::process::pin_to_cpu(cpu).map_err(|e| e.to_string())?;
        }
        match flag("--transport").as_deref() {
            Some("iceoryx2") => runtime::serve(&wargs, shape, |msg, out| echo_step(msg, out, shape))
                .map(|_| ())
                .map_err(|e| e.to_string()),
            Some("unix") => {
                let path = flag("--socket").ok_or("--transport unix needs --socket PATH")?;
                let mut stream = UnixStream::connect(&path).map_err(|e| format!("{path}: {e}"))?;
                let mut recv = vec![0u64; HEADER_WORDS + action_words(shape.envs, ACT_DIM)];
                let mut send = vec![0u64; HEADER_WORDS + observation_words(shape.envs, OBS_DIM)];
                header_to_words(&shape.header(message::HELLO, 0, 1, 0), &mut send[..HEADER_WORDS]);
                echo_step(
                    None,
                    &mut ObservationsMut::view(&mut send[HEADER_WORDS..], shape.envs, OBS_DIM)
                        .map_err(|e| e.to_string())?,
                    shape,
                );
                stream.write_all(as_bytes(&send)).map_err(|e| e.to_string())?;
                for seq in 1u64.. {
                    if stream.read_exact(as_bytes_mut(&mut recv)).is_err() {
                        return Ok(()); // the learner closed the socket
                    }
                    header_of_words(&recv)
                        .check(&shape.header(message::ACTIONS, 0, 1, seq))
                        .map_err(|e| e.to_string())?;
                    let actions =
                        Actions::view(&recv[HEADER_WORDS..], shape.envs, ACT_DIM).map_err(|e| e.to_string())?;
                    header_to_words(&shape.header(message::OBSERVATIONS, 0, 1, seq), &mut send[..HEADER_WORDS]);
                    echo_step(
                        Some(&actions),
                        &mut ObservationsMut::view(&mut send[HEADER_WORDS..], shape.envs, OBS_DIM)
                            .map_err(|e| e.to_string())?,
                        shape,
                    );
                    stream.write_all(as_bytes(&send)).map_err(|e| e.to_string())?;
                }
                Ok(())
            }
            other => Err(format!("--transport must be iceoryx2 or unix, got {other:?}")),
        }
    };
    match run() {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("qphil ipc-echo-worker: error: {e}");
            2
        }
    }
}
