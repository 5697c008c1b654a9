//! `qphil bench`: the simulator, the network core and the learner <-> worker transport.

use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::Subcommand;
use serde_json::json;

use super::EnvArgs;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// The network core: MLP and GPT train steps, MLP inference latency (one thread).
    Nn {
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Also the larger GPT shape (batch 256 x context 64).
        #[arg(long)]
        large_gpt: bool,
        /// Only the GPT step (batch 64 x context 32): the short runs that
        /// `benches/gpt_vs_torch.sh` alternates with PyTorch's.
        #[arg(long, conflicts_with = "large_gpt")]
        gpt_only: bool,
        /// Threads for large matrix products.
        #[arg(long, default_value_t = 1)]
        threads: usize,
    },
    /// Learner <-> worker round trips (p50, p99, p99.9) through iceoryx2 and a Unix socket,
    /// one echo worker process with a trivial env step, antmaze-sized messages.
    Ipc {
        /// Envs per message (comma-separated list).
        #[arg(long, value_delimiter = ',', default_values_t = [1usize, 64, 256])]
        envs: Vec<usize>,
        /// Timed round trips per transport and env count.
        #[arg(long, default_value_t = 5000)]
        round_trips: usize,
        /// The poll-before-block time of the spinning iceoryx2 row, microseconds.
        #[arg(long, default_value_t = runtime::rollout::DEFAULT_SPIN.as_micros() as u64)]
        spin_us: u64,
        /// Pin the learner and the echo worker to these logical CPUs: `LEARNER,WORKER`
        /// (the same CPU, or two).
        #[arg(long, value_delimiter = ',')]
        pin: Option<Vec<usize>>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Milliseconds per update of each baseline agent on one thread, ant shapes (29-d states
    /// and goals, 8-d actions), with each update's FLOPs, GFLOP/s and its products-alone floor.
    Agents {
        /// Comma-separated: hiql, gciql, gcivl, gcbc.
        #[arg(long, value_delimiter = ',', default_values_t = ["hiql".to_string(), "gciql".into(), "gcivl".into(), "gcbc".into()])]
        agents: Vec<String>,
        /// Batch 256 and 256 x 2 networks (QPHIL's policy size) instead of OGBench's batch
        /// 1024 and 512 x 3.
        #[arg(long)]
        small: bool,
        /// Timed blocks (the median is reported).
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Updates per timed block.
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// A trace of an agent's first updates on fixed random batches (initial weights, batches,
    /// first metrics and gradients, final weights) for `benches/ogbench_agreement.py`.
    Trace {
        /// hiql, hiql-norep or gcivl.
        kind: String,
        /// The safetensors file to write.
        #[arg(long)]
        out: std::path::PathBuf,
        /// Hidden widths of every network (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = [64usize, 64])]
        hidden: Vec<usize>,
        #[arg(long, default_value_t = 128)]
        batch: usize,
        #[arg(long, default_value_t = 10)]
        updates: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Env steps per second of a batch of envs under random actions (one thread).
    Sim {
        #[command(flatten)]
        env: EnvArgs,
        /// Envs in the batch.
        #[arg(long, default_value_t = 1)]
        envs: usize,
        /// Batch steps.
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        #[command(flatten)]
        physics: AntPhysicsArgs,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The ant's stability sweep: episodes from random pairs under random or expert actions,
    /// counting blow-ups, launches and flips, with joint-limit, gait and expert figures.
    Stability {
        #[command(flatten)]
        env: EnvArgs,
        /// random (every episode runs to the maze's limit) or expert (ends on success).
        #[arg(long, default_value = "random")]
        policy: String,
        /// Episodes (one random start/goal pair each).
        #[arg(long, default_value_t = 2000)]
        episodes: usize,
        /// Threads the episodes are split over (the report does not depend on it).
        #[arg(long, default_value_t = 2)]
        threads: usize,
        #[command(flatten)]
        physics: AntPhysicsArgs,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// The ant's integration settings, for the simulator benchmarks.
#[derive(clap::Args)]
pub struct AntPhysicsArgs {
    /// rapier solver iterations (substeps) per physics step of the ant (default: the ant's).
    #[arg(long)]
    solver_iterations: Option<usize>,
    /// rapier internal PGS iterations per substep (default: the ant's).
    #[arg(long)]
    pgs_iterations: Option<usize>,
    /// rapier stabilization iterations per substep (default: the ant's).
    #[arg(long)]
    stabilization_iterations: Option<usize>,
    /// One wall box per wall cell instead of one per horizontal run.
    #[arg(long)]
    no_merge_walls: bool,
}

impl AntPhysicsArgs {
    fn apply(&self, spec: &mut sim_workers::EnvSpec) -> Result<()> {
        if let Some(n) = self.solver_iterations {
            if n == 0 {
                bail!("--solver-iterations must be at least 1");
            }
            spec.ant.solver_iterations = n;
        }
        if let Some(n) = self.pgs_iterations {
            if n == 0 {
                bail!("--pgs-iterations must be at least 1");
            }
            spec.ant.pgs_iterations = n;
        }
        if let Some(n) = self.stabilization_iterations {
            spec.ant.stabilization_iterations = n;
        }
        spec.ant.merge_walls = !self.no_merge_walls;
        Ok(())
    }
}

pub fn run(command: BenchCommand) -> Result<()> {
    match command {
        BenchCommand::Nn { json: as_json, large_gpt, gpt_only, threads } => {
            use qphil::bench::nn;
            learner::nn::set_threads(threads);
            let mut r = serde_json::Map::new();
            r.insert("threads".into(), json!(learner::nn::threads()));
            if !gpt_only {
                r.insert("mlp_512x3_b1024_train_ms".into(), json!(nn::mlp_train_ms(512, 1024)));
                r.insert("mlp_256x3_b256_train_ms".into(), json!(nn::mlp_train_ms(256, 256)));
                r.insert("mlp_512x3_b1_infer_us".into(), json!(nn::mlp_infer_us(1)));
                r.insert("mlp_512x3_b1_infer_bf16_us".into(), json!(nn::mlp_infer_copy_us("bf16")));
                r.insert("mlp_512x3_b1_infer_int8_us".into(), json!(nn::mlp_infer_copy_us("int8")));
                r.insert("mlp_512x3_b64_infer_us".into(), json!(nn::mlp_infer_us(64)));
            }
            r.insert("gpt_2l_d128_b64_ctx32_train_ms".into(), json!(nn::gpt_train_ms(64, 32)));
            // (--gpt-only and --large-gpt exclude each other.)
            if large_gpt {
                r.insert("gpt_2l_d128_b256_ctx64_train_ms".into(), json!(nn::gpt_train_ms(256, 64)));
            }
            if as_json {
                println!("{}", serde_json::to_string_pretty(&serde_json::Value::Object(r))?);
            } else {
                for (k, v) in r {
                    println!("{k:<34} {v}");
                }
            }
            Ok(())
        }
        BenchCommand::Sim { env, envs, steps, physics, seed, json } => {
            let mut spec = env.spec()?;
            physics.apply(&mut spec)?;
            if envs == 0 || steps == 0 {
                bail!("--envs and --steps must be at least 1");
            }
            let r = qphil::bench::sim(Arc::new(spec), envs, steps, seed).map_err(anyhow::Error::msg)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                "{} ({}, {} envs x {} steps): {:.0} env steps/s, {:.1} us per env step, {:.0} physics steps/s, {} episodes reset, {} physics errors",
                r.env, r.physics, r.envs, r.steps_per_env, r.env_steps_per_s, r.us_per_env_step, r.physics_steps_per_s, r.episodes_reset, r.physics_errors
            );
            }
            Ok(())
        }
        BenchCommand::Stability { env, policy, episodes, threads, physics, seed } => {
            let mut spec = env.spec()?;
            physics.apply(&mut spec)?;
            let policy = qphil::bench::stability::Policy::parse(&policy)
                .ok_or_else(|| anyhow::anyhow!("--policy must be random or expert, not `{policy}`"))?;
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let r = qphil::bench::stability::stability(spec, policy, episodes, seed, threads)
                .map_err(anyhow::Error::msg)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
            Ok(())
        }
        BenchCommand::Agents { agents, small, reps, steps, json: as_json } => {
            learner::nn::set_threads(1);
            let (hidden, batch) = if small { (vec![256, 256], 256) } else { (vec![512, 512, 512], 1024) };
            let spec = learner::agents::speed::SpeedSpec { obs_dim: 29, act_dim: 8, hidden, batch };
            let mut all = Vec::new();
            for a in &agents {
                let r = learner::agents::speed::measure(a, &spec, reps, steps).map_err(anyhow::Error::msg)?;
                if !as_json {
                    println!(
                        "{:<6} batch {} x {:?}, {}-d goals: {:.2} ms per update (min {:.2}, max {:.2}), {:.3} GFLOP, {:.1} GFLOP/s; products alone {:.2} ms ({:.0}% of the update)",
                        r.agent, spec.batch, spec.hidden, r.goal_dim, r.ms_per_update, r.ms_min, r.ms_max,
                        r.gflop_per_update, r.gflops, r.floor_ms, 100.0 * r.floor_share
                    );
                }
                all.push(r);
            }
            if as_json {
                println!("{}", serde_json::to_string(&json!({"spec": spec, "agents": all}))?);
            }
            Ok(())
        }
        BenchCommand::Trace { kind, out, hidden, batch, updates, seed } => {
            if hidden.contains(&0) || batch == 0 || updates == 0 {
                bail!("--hidden, --batch and --updates must be positive");
            }
            let spec = learner::agents::trace::TraceSpec { obs_dim: 29, act_dim: 8, hidden, batch, updates, seed };
            let bytes = learner::agents::trace::trace(&kind, &spec).map_err(anyhow::Error::msg)?;
            qphil_data::files::write_atomically(&out, |w| std::io::Write::write_all(w, &bytes))
                .map_err(anyhow::Error::msg)?;
            println!("{kind}: {updates} updates traced into {}", out.display());
            Ok(())
        }
        BenchCommand::Ipc { envs, round_trips, spin_us, pin, json: as_json } => {
            if envs.contains(&0) || round_trips == 0 {
                bail!("--envs and --round-trips must be at least 1");
            }
            let pin = match pin.as_deref() {
                None => None,
                Some(&[learner, worker]) => Some([learner, worker]),
                Some(other) => bail!("--pin takes two CPUs, LEARNER,WORKER, got {other:?}"),
            };
            let mut all = Vec::new();
            for m in envs {
                let r = qphil::bench::ipc::ipc(m, round_trips, Duration::from_micros(spin_us), pin)
                    .map_err(anyhow::Error::msg)?;
                if !as_json {
                    let spin_name = format!("iceoryx2, poll {spin_us} us then block");
                    for (name, t) in [
                        ("iceoryx2, blocking", &r.iceoryx2_blocking),
                        (spin_name.as_str(), &r.iceoryx2_spin),
                        ("unix socket, blocking", &r.unix_socket),
                    ] {
                        println!(
                        "{m:>4} envs, {name:<32}: round trip p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, mean {:.1} us = {:.2} us per env step ({} + {} bytes)",
                        t.p50_us, t.p99_us, t.p999_us, t.mean_us, t.per_env_step_us, r.action_bytes, r.observation_bytes
                    );
                    }
                }
                all.push(r);
            }
            if as_json {
                println!("{}", serde_json::to_string_pretty(&all)?);
            }
            Ok(())
        }
    }
}
