//! `qphil eval`: a policy over tasks, in process or through the runtime's worker processes,
//! into results.json.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::{Args, ValueEnum};
use learner::agents::AgentOverrides;
use qphil::eval::{set_name, EvalRequest, Report};
use sim_workers::TaskSet;

use super::{env_spec, physics_of, AgentArgs, LocalRunArgs, PhysicsArg};

#[derive(Clone, Copy, ValueEnum)]
enum PolicyArg {
    /// The scripted BFS-waypoint expert (trot for the ant, PD for the point mass).
    Expert,
}

#[derive(Clone, Copy, ValueEnum)]
enum TasksArg {
    /// The D4RL start/goal pair.
    D4rl,
    /// OGBench's 5 evaluation tasks.
    Ogbench,
}

#[derive(Args)]
pub struct EvalArgs {
    /// The scripted expert (`--policy expert`), the reference point of every table.
    #[arg(long, value_enum, required_unless_present = "checkpoint", conflicts_with = "checkpoint")]
    policy: Option<PolicyArg>,
    /// A `qphil train qphil` output folder: evaluate that QPHIL agent.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[command(flatten)]
    agent: AgentArgs,
    /// antmaze-MAZE or pointmaze-MAZE.
    #[arg(long)]
    env: String,
    /// A maze text file, for antmaze-custom / pointmaze-custom.
    #[arg(long)]
    maze_file: Option<PathBuf>,
    /// Ant physics variant (default d4rl).
    #[arg(long, value_enum)]
    physics: Option<PhysicsArg>,
    /// Random start/goal pairs.
    #[arg(long, conflicts_with = "tasks")]
    pairs: Option<usize>,
    /// The benchmark's fixed tasks instead of random pairs.
    #[arg(long, value_enum)]
    tasks: Option<TasksArg>,
    /// Episodes per fixed task (D4RL: of the one pair; OGBench: of each of the 5).
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    local: LocalRunArgs,
    /// Finish an interrupted run: keep the episodes already in --out, run the others. With
    /// more --pairs than the file's (the same seed), extend it: its pairs are the run's first.
    #[arg(long)]
    resume: bool,
    /// Run the episodes on these hosts instead: their zenoh endpoints (`tcp/IP:PORT`,
    /// comma-separated), each served by `qphil host --listen ENDPOINT`. Each host's own
    /// flags set where its episodes run; the results are those of one host.
    #[arg(long, value_delimiter = ',', conflicts_with_all = ["workers", "jobs"])]
    hosts: Vec<String>,
    /// With --hosts: a zenoh config file (JSON5) for the sessions to the hosts (each gets
    /// its host's endpoint).
    #[arg(long, requires = "hosts")]
    zenoh_config: Option<PathBuf>,
    /// With --hosts: tasks per chunk handed to a host.
    #[arg(long, default_value_t = 64, requires = "hosts")]
    chunk: usize,
    /// With --hosts: seconds a host may take to answer a chunk; a host silent for longer is
    /// lost and its chunks go to the others.
    #[arg(long, default_value_t = 600.0, requires = "hosts")]
    host_timeout: f64,
    /// Output JSON file.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: EvalArgs) -> Result<()> {
    let EvalArgs {
        policy,
        checkpoint,
        agent,
        env,
        maze_file,
        physics,
        pairs,
        tasks,
        episodes,
        seed,
        local,
        resume,
        hosts,
        zenoh_config,
        chunk,
        host_timeout,
        out,
    } = a;

    let overrides = agent.overrides();
    if checkpoint.is_none() && overrides != AgentOverrides::default() {
        bail!("--replan, --constrain-plans, --keep-goal-policy, --step-back and --approach-step set how a --checkpoint agent acts; the scripted expert has none of them");
    }
    let spec = Arc::new(env_spec(&env, maze_file.as_deref(), physics)?);
    let set = match (pairs, tasks) {
        (Some(n), None) => TaskSet::Random { count: n },
        (None, Some(TasksArg::D4rl)) => TaskSet::D4rl { episodes },
        (None, Some(TasksArg::Ogbench)) => TaskSet::Ogbench { episodes },
        _ => bail!("give --pairs N or --tasks d4rl|ogbench"),
    };
    local.check()?;
    let env_args = qphil::sim_worker::env_args(&env, maze_file.as_deref(), physics.map(physics_of));
    let execution = local.local().execution(env_args)?;
    let previous = if resume {
        if !out.exists() {
            bail!("--resume: {} does not exist", out.display());
        }
        Some(Report::load(&out)?)
    } else {
        None
    };
    // SIGINT / SIGTERM stop the run; the episodes finished so far are written.
    runtime::process::install_termination_handler();
    if !hosts.is_empty() {
        if !(host_timeout > 0.0 && host_timeout.is_finite()) {
            bail!("--host-timeout must be a positive number of seconds");
        }
        let env = EnvOf { env: &env, maze_file: maze_file.as_deref(), physics: physics.map(physics_of) };
        let plan = Hosts { endpoints: hosts, zenoh_config, chunk, deadline: Duration::from_secs_f64(host_timeout) };
        let report = on_hosts(spec, set, seed, env, checkpoint.as_deref(), overrides, plan, previous, &out)?;
        return finish(report, &out);
    }
    let what = format!("{}: {}, {}", spec.name, set_name(set), execution.describe());
    let request =
        EvalRequest { spec, set, seed, execution, resume: previous, show_progress: true, partial: Some(out.clone()) };
    let report = match (policy, checkpoint) {
        (_, Some(dir)) => {
            eprintln!("{what}, agent of {}", dir.display());
            qphil::agents::evaluate_checkpoint(request, &dir, overrides)?
        }
        (Some(PolicyArg::Expert), None) => {
            eprintln!("{what}, scripted expert");
            qphil::eval::evaluate_expert(request)?
        }
        (None, None) => bail!("give --policy expert or --checkpoint DIR"),
    };
    finish(report, &out)
}

/// Writes the report; an interrupted run exits with 130.
fn finish(report: Report, out: &std::path::Path) -> Result<()> {
    report.save(out)?;
    println!("{}; wrote {}", report.summary(), out.display());
    if let Some(m) = &report.failure_motion {
        println!(
            "failures: {} ({} in the goal's cell, {} stalled, {} still moving toward the goal{})",
            m.failures,
            m.in_goal_cell,
            m.stalled,
            m.moving,
            if m.unclassified > 0 { format!(", {} unclassified", m.unclassified) } else { String::new() }
        );
    }
    if let Some(d) = &report.diagnostics {
        println!(
            "plans: {} failures with a bad plan, {} on the way{}, {} in the goal's landmark",
            d.failures_with_a_bad_plan,
            d.failures_on_the_way,
            d.failures_on_the_way_off_plan.map(|n| format!(" ({n} of them off the plan)")).unwrap_or_default(),
            d.failures_in_goal_landmark
        );
    }
    if !report.complete {
        eprintln!("interrupted: {} episodes written; `--resume` runs the rest", report.episodes.len());
        std::process::exit(130);
    }
    Ok(())
}

/// The env flags, as `--hosts` sends them.
struct EnvOf<'a> {
    env: &'a str,
    maze_file: Option<&'a std::path::Path>,
    physics: Option<sim_workers::ant::Physics>,
}

/// The `--hosts` flags.
struct Hosts {
    endpoints: Vec<String>,
    zenoh_config: Option<PathBuf>,
    chunk: usize,
    deadline: Duration,
}

/// `qphil eval --hosts`: the run spread over hosts (the expert without a checkpoint).
#[allow(clippy::too_many_arguments)]
fn on_hosts(
    spec: Arc<sim_workers::EnvSpec>,
    set: TaskSet,
    seed: u64,
    env: EnvOf,
    checkpoint: Option<&std::path::Path>,
    overrides: AgentOverrides,
    plan: Hosts,
    resume: Option<Report>,
    out: &std::path::Path,
) -> Result<Report> {
    #[cfg(not(feature = "hosts"))]
    {
        let _ = (spec, set, seed, env.env, env.maze_file, env.physics, checkpoint, overrides, resume, out);
        let _ = (plan.endpoints, plan.zenoh_config, plan.chunk, plan.deadline);
        bail!("this qphil was built without the `hosts` feature: rebuild with `--features hosts` for --hosts")
    }
    #[cfg(feature = "hosts")]
    {
        use qphil::hosts::{bundle::Bundle, coordinator, env_fingerprint, EnvWire, Job, PolicyWire};
        let (policy, policy_wire, bundle) = match checkpoint {
            Some(dir) => {
                let agent = qphil::agents::load_for(dir, &overrides, &spec)?;
                let bundle = Bundle::read(dir)?;
                let wire = PolicyWire::Checkpoint { hash: bundle.hash(), overrides };
                (agent.describe(), wire, Some(bundle))
            }
            None => ("expert".to_string(), PolicyWire::Expert, None),
        };
        let job = Job {
            protocol: qphil::hosts::PROTOCOL,
            version: qphil::hosts::VERSION.into(),
            run: coordinator::new_run_id(),
            env: EnvWire::new(env.env, env.maze_file, env.physics)?,
            env_fingerprint: env_fingerprint(&spec),
            policy: policy_wire,
            seed,
        };
        eprintln!(
            "{}: {}, {} hosts, chunks of {}, {policy}",
            spec.name,
            set_name(set),
            plan.endpoints.len(),
            plan.chunk
        );
        coordinator::evaluate(coordinator::HostsRequest {
            spec,
            set,
            seed,
            policy,
            job,
            bundle,
            plan: coordinator::HostsPlan {
                endpoints: plan.endpoints,
                zenoh_file: plan.zenoh_config,
                chunk: plan.chunk,
                deadline: plan.deadline,
            },
            resume,
            show_progress: true,
            partial: Some(out.to_path_buf()),
        })
    }
}
