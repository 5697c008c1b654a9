//! `qphil host`: serve chunks of evaluation tasks to `qphil eval --hosts` coordinators over
//! zenoh, running them with the local runtime.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::Args;

use super::{default_jobs, env_spec, PhysicsArg};

#[derive(Args)]
pub struct HostArgs {
    /// zenoh endpoints to listen on (`tcp/IP:PORT`, comma-separated); coordinators connect
    /// to one of them.
    #[arg(long, value_delimiter = ',', required_unless_present = "zenoh_config")]
    listen: Vec<String>,
    /// A zenoh config file (JSON5); --listen replaces its listen endpoints.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Simulator worker processes per chunk (the iceoryx2 runtime); 0 runs in this process.
    #[arg(long, default_value_t = 0)]
    workers: usize,
    /// Threads of the in-process path (`--workers 0`; default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Envs per worker process (or per thread in process).
    #[arg(long, default_value_t = 16)]
    envs_per_worker: usize,
    /// Seconds a worker may stay silent before it is treated as dead and replaced.
    #[arg(long, default_value_t = 30.0)]
    worker_timeout: f64,
    /// Microseconds the processes poll shared memory before blocking (as `qphil eval`).
    #[arg(long)]
    spin_us: Option<u64>,
    /// Where received checkpoints and mazes are kept (default: ~/.cache/qphil/host).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Serve only this checkpoint folder (nothing is received); a run of another is refused.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Serve only this env (antmaze-MAZE or pointmaze-MAZE); a run of another is refused.
    #[arg(long)]
    env: Option<String>,
    /// With --env: a maze text file, for antmaze-custom / pointmaze-custom.
    #[arg(long, requires = "env")]
    maze_file: Option<PathBuf>,
    /// With --env: the ant physics variant (default d4rl).
    #[arg(long, value_enum, requires = "env")]
    physics: Option<PhysicsArg>,
}

#[cfg(feature = "hosts")]
pub fn run(a: HostArgs) -> Result<()> {
    use qphil::hosts::host::{serve, HostOptions, LocalRun};
    if a.envs_per_worker == 0 {
        bail!("--envs-per-worker must be at least 1");
    }
    if !(a.worker_timeout > 0.0 && a.worker_timeout.is_finite()) {
        bail!("--worker-timeout must be a positive number of seconds");
    }
    if a.workers > 0 && a.jobs.is_some() {
        bail!("--jobs is the thread count of the in-process path (--workers 0)");
    }
    let env = match &a.env {
        Some(e) => Some(env_spec(e, a.maze_file.as_deref(), a.physics)?),
        None => None,
    };
    let zenoh = qphil::hosts::zenoh_config(a.zenoh_config.as_deref(), "peer", &a.listen, &[])?;
    let local = LocalRun {
        workers: a.workers,
        jobs: a.jobs.unwrap_or_else(default_jobs),
        envs: a.envs_per_worker,
        worker_timeout: Duration::from_secs_f64(a.worker_timeout),
        spin: a.spin_us.map(Duration::from_micros).unwrap_or_else(|| runtime::rollout::default_spin(a.workers)),
    };
    runtime::process::install_termination_handler();
    serve(HostOptions {
        zenoh,
        listen: a.listen,
        local,
        cache: a.cache.unwrap_or_else(qphil::hosts::default_cache),
        checkpoint: a.checkpoint,
        env,
    })
}

#[cfg(not(feature = "hosts"))]
pub fn run(_: HostArgs) -> Result<()> {
    let _ = (default_jobs, env_spec, Duration::ZERO);
    bail!("this qphil was built without the `hosts` feature: rebuild with `--features hosts` for `qphil host`")
}
