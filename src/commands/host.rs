//! `qphil host`: serve chunks of evaluation tasks to `qphil eval --hosts` coordinators over
//! zenoh, running them with the local runtime.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::{env_spec, LocalRunArgs, PhysicsArg};

#[derive(Args)]
pub struct HostArgs {
    /// zenoh endpoints to listen on (`tcp/IP:PORT`, comma-separated); coordinators connect
    /// to one of them.
    #[arg(long, value_delimiter = ',', required_unless_present = "zenoh_config")]
    listen: Vec<String>,
    /// A zenoh config file (JSON5); --listen replaces its listen endpoints.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Where this host runs each chunk's episodes, as `qphil eval` does.
    #[command(flatten)]
    local: LocalRunArgs,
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
    use qphil::hosts::host::{serve, HostOptions};
    a.local.check()?;
    let env = match &a.env {
        Some(e) => Some(env_spec(e, a.maze_file.as_deref(), a.physics)?),
        None => None,
    };
    let zenoh = qphil::hosts::zenoh_config(a.zenoh_config.as_deref(), "peer", &a.listen, &[])?;
    runtime::process::install_termination_handler();
    serve(HostOptions {
        zenoh,
        listen: a.listen,
        local: a.local.local(),
        cache: a.cache.unwrap_or_else(qphil::hosts::default_cache),
        checkpoint: a.checkpoint,
        env,
    })
}

#[cfg(not(feature = "hosts"))]
pub fn run(a: HostArgs) -> Result<()> {
    let _ = (a.listen, a.zenoh_config, a.local, a.cache, a.checkpoint, a.env, a.maze_file, a.physics, env_spec);
    anyhow::bail!("this qphil was built without the `hosts` feature: rebuild with `--features hosts` for `qphil host`")
}
