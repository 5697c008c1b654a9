//! `qphil`: the command-line program. One subcommand per job; see `qphil --help`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use serde_json::json;

use qphil::eval::{Execution, Report};
use qphil::render::{read_trajectories, Picture};
use sim_workers::ant::Physics;
use sim_workers::maze::{Maze, BUILTIN_MAZES};
use sim_workers::collect::{collect, CollectConfig, Style};
use sim_workers::dataset::Dataset;
use sim_workers::{EnvSpec, TaskSet};

#[derive(Parser)]
#[command(name = "qphil", version, about = "Offline goal-conditioned RL for long-range navigation (QPHIL) on a rapier AntMaze")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The small built-in default job on the medium maze: a point-mass dataset from the noisy
    /// expert with its coverage map, and the expert evaluated on point mass and ant.
    Demo {
        /// Output folder.
        #[arg(long, default_value = "qphil-demo")]
        out: PathBuf,
        /// Seed of tasks and actions.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// List the built-in mazes.
    Mazes {
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Facts about an env.
    Env {
        #[command(subcommand)]
        command: EnvCommand,
    },
    /// Draw a maze top-down as PNG, optionally with trajectories over it.
    Render {
        #[command(flatten)]
        env: EnvArgs,
        /// Output PNG file.
        #[arg(long)]
        out: PathBuf,
        /// Trajectory file(s): one `x y` (or `x,y`) per line, a blank line between trajectories.
        #[arg(long)]
        trajectory: Vec<PathBuf>,
        /// A dataset (.npz) whose coverage is drawn as a heat map.
        #[arg(long)]
        dataset: Option<PathBuf>,
    },
    /// Collect an offline dataset with the noisy scripted expert (.npz, OGBench's keys).
    Collect {
        #[command(flatten)]
        env: EnvArgs,
        /// diverse | play | navigate | stitch.
        #[arg(long, value_enum)]
        style: StyleArg,
        /// Episodes (default: the benchmark's size for the style and maze).
        #[arg(long)]
        episodes: Option<usize>,
        /// Steps per episode (default: the benchmark's).
        #[arg(long)]
        steps: Option<usize>,
        /// Standard deviation of the Gaussian action noise.
        #[arg(long, default_value_t = 0.2)]
        noise: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Threads (default: all cores). The file does not depend on it.
        #[arg(long)]
        jobs: Option<usize>,
        /// Output .npz file (written to a temporary name, then renamed).
        #[arg(long)]
        out: PathBuf,
    },
    /// Facts about a dataset file.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// Evaluate a policy over tasks and write results.json (success rate with a 95% interval,
    /// one entry per episode).
    Eval {
        /// The policy: `expert` (the scripted expert; QPHIL checkpoints come with the learner).
        #[arg(long, value_enum)]
        policy: PolicyArg,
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
        /// Threads of the in-process path (`--workers 0`; default: all cores).
        #[arg(long)]
        jobs: Option<usize>,
        /// Simulator worker processes (the iceoryx2 runtime); 0 runs in this process.
        #[arg(long, default_value_t = 0)]
        workers: usize,
        /// Envs per worker process (or per thread in process).
        #[arg(long, alias = "envs-per-job", default_value_t = 16)]
        envs_per_worker: usize,
        /// Seconds a worker may stay silent before it is treated as dead and replaced.
        #[arg(long, default_value_t = 30.0)]
        worker_timeout: f64,
        /// Microseconds the learner and the workers poll shared memory for an answer before
        /// blocking on an event (0: block at once). Default: 50 when the learner and the
        /// workers have a core each, else 0 (polling processes would take turns on a core).
        #[arg(long)]
        spin_us: Option<u64>,
        /// Finish an interrupted run: keep the episodes already in --out, run the others.
        #[arg(long)]
        resume: bool,
        /// Output JSON file.
        #[arg(long)]
        out: PathBuf,
    },
    /// The trivial worker of `qphil bench ipc` (started by the bench, not by hand).
    #[command(hide = true)]
    IpcEchoWorker {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// A simulator worker process (started by the runtime, not by hand).
    #[command(hide = true)]
    SimWorker {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
}

#[derive(Subcommand)]
enum EnvCommand {
    /// obs_dim, act_dim, maze size, free cells, episode limit, physics, timestep, frame_skip.
    Info {
        #[command(flatten)]
        env: EnvArgs,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Transitions, episodes, metadata and per-cell coverage.
    Info {
        file: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum StyleArg {
    /// D4RL-like: random start and goal cells, 1001-step episodes, the goal kept after arrival.
    Diverse,
    /// As diverse, goals from the maze's `g` cells.
    Play,
    /// OGBench-like: random vertex-cell goals, a new goal on arrival.
    Navigate,
    /// OGBench-like: 201-step episodes to a cell exactly 4 BFS steps away.
    Stitch,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The network core: MLP and GPT train steps, MLP inference latency (one thread).
    Nn {
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Also the larger GPT shape (batch 256 x context 64).
        #[arg(long)]
        large_gpt: bool,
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
        /// Print JSON.
        #[arg(long)]
        json: bool,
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
        /// rapier solver iterations of the ant (default: the ant's default).
        #[arg(long)]
        solver_iterations: Option<usize>,
        /// One wall box per wall cell instead of one per horizontal run.
        #[arg(long)]
        no_merge_walls: bool,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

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

#[derive(Clone, Copy, ValueEnum)]
enum PhysicsArg {
    /// D4RL / OGBench: timestep 0.02 s, frame_skip 5, 30 N m.
    D4rl,
    /// Gymnasium-Robotics: timestep 0.01 s, frame_skip 5, 150 N m.
    Gymnasium,
}

#[derive(Args)]
struct EnvArgs {
    /// antmaze-MAZE or pointmaze-MAZE; MAZE is a built-in (`qphil mazes`) or `custom`.
    env: String,
    /// A maze text file, for antmaze-custom / pointmaze-custom.
    #[arg(long)]
    maze_file: Option<PathBuf>,
    /// Ant physics variant (default d4rl).
    #[arg(long, value_enum)]
    physics: Option<PhysicsArg>,
}

impl EnvArgs {
    fn spec(&self) -> Result<EnvSpec> {
        env_spec(&self.env, self.maze_file.as_deref(), self.physics)
    }
}

fn physics_of(p: PhysicsArg) -> Physics {
    match p {
        PhysicsArg::D4rl => Physics::D4rl,
        PhysicsArg::Gymnasium => Physics::Gymnasium,
    }
}

fn env_spec(env: &str, maze_file: Option<&Path>, physics: Option<PhysicsArg>) -> Result<EnvSpec> {
    EnvSpec::parse(env, maze_file, physics.map(physics_of)).map_err(anyhow::Error::msg)
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Mazes { json } => mazes(json),
        Command::Env { command: EnvCommand::Info { env, json } } => env_info(&env.spec()?, json),
        Command::Render { env, out, trajectory, dataset } => render(&env.spec()?, &out, &trajectory, dataset.as_deref()),
        Command::Collect { env, style, episodes, steps, noise, seed, jobs, out } => {
            let spec = env.spec()?;
            let style = match style {
                StyleArg::Diverse => Style::Diverse,
                StyleArg::Play => Style::Play,
                StyleArg::Navigate => Style::Navigate,
                StyleArg::Stitch => Style::Stitch,
            };
            let (de, ds) = style.default_size(spec.maze.name());
            let cfg = CollectConfig { style, episodes: episodes.unwrap_or(de), steps: steps.unwrap_or(ds), noise, seed };
            let jobs = jobs.unwrap_or_else(default_jobs);
            eprintln!("{} {}: {} episodes x {} steps, noise {}, seed {}, {jobs} threads", spec.name, style.name(), cfg.episodes, cfg.steps, noise, seed);
            let line = qphil::progress::ProgressLine::new();
            let data = collect(&spec, &cfg, jobs, &|done, total| {
                let rate = (done * cfg.steps) as f64 / line.elapsed().max(1e-9);
                line.update("episodes", done, total, &format!("{rate:.0} transitions/s"));
            })
            .map_err(anyhow::Error::msg)?;
            let bytes = save_dataset(&data, &out)?;
            println!("wrote {} ({} transitions, {} episodes, {:.1} MB) in {:.0}s", out.display(), data.len(), cfg.episodes, bytes as f64 / 1e6, line.elapsed());
            Ok(())
        }
        Command::Dataset { command: DatasetCommand::Info { file, json } } => dataset_info(&file, json),
        Command::Bench { command: BenchCommand::Nn { json: as_json, large_gpt, threads } } => {
            use qphil::bench::nn;
            learner::nn::set_threads(threads);
            let mut r = serde_json::Map::new();
            r.insert("threads".into(), json!(learner::nn::threads()));
            r.insert("mlp_512x3_b1024_train_ms".into(), json!(nn::mlp_train_ms(512, 1024)));
            r.insert("mlp_256x3_b256_train_ms".into(), json!(nn::mlp_train_ms(256, 256)));
            r.insert("mlp_512x3_b1_infer_us".into(), json!(nn::mlp_infer_us(1)));
            r.insert("mlp_512x3_b1_infer_bf16_us".into(), json!(nn::mlp_infer_bf16_us()));
            r.insert("mlp_512x3_b64_infer_us".into(), json!(nn::mlp_infer_us(64)));
            r.insert("gpt_2l_d128_b64_ctx32_train_ms".into(), json!(nn::gpt_train_ms(64, 32)));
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
        Command::Bench { command: BenchCommand::Sim { env, envs, steps, solver_iterations, no_merge_walls, seed, json } } => {
            let mut spec = env.spec()?;
            if let Some(n) = solver_iterations {
                if n == 0 {
                    bail!("--solver-iterations must be at least 1");
                }
                spec.ant.solver_iterations = n;
            }
            spec.ant.merge_walls = !no_merge_walls;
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
        Command::Demo { out, seed } => demo(&out, seed),
        Command::IpcEchoWorker { args } => std::process::exit(qphil::bench::ipc::echo_worker(&args)),
        Command::Bench { command: BenchCommand::Ipc { envs, round_trips, spin_us, json: as_json } } => {
            if envs.contains(&0) || round_trips == 0 {
                bail!("--envs and --round-trips must be at least 1");
            }
            let mut all = Vec::new();
            for m in envs {
                let r = qphil::bench::ipc::ipc(m, round_trips, Duration::from_micros(spin_us)).map_err(anyhow::Error::msg)?;
                if !as_json {
                    let spin_name = format!("iceoryx2, poll {spin_us} us then block");
                    for (name, t) in [("iceoryx2, blocking", &r.iceoryx2_blocking), (spin_name.as_str(), &r.iceoryx2_spin), ("unix socket, blocking", &r.unix_socket)] {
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
        Command::SimWorker { args } => std::process::exit(sim_workers::worker::main_with_args(&args)),
        Command::Eval { policy: PolicyArg::Expert, env, maze_file, physics, pairs, tasks, episodes, seed, jobs, workers, envs_per_worker, worker_timeout, spin_us, resume, out } => {
            let spec = Arc::new(env_spec(&env, maze_file.as_deref(), physics)?);
            let set = match (pairs, tasks) {
                (Some(n), None) => TaskSet::Random { count: n },
                (None, Some(TasksArg::D4rl)) => TaskSet::D4rl { episodes },
                (None, Some(TasksArg::Ogbench)) => TaskSet::Ogbench { episodes },
                _ => bail!("give --pairs N or --tasks d4rl|ogbench"),
            };
            if envs_per_worker == 0 {
                bail!("--envs-per-worker must be at least 1");
            }
            if !(worker_timeout > 0.0 && worker_timeout.is_finite()) {
                bail!("--worker-timeout must be a positive number of seconds");
            }
            if workers > 0 && jobs.is_some() {
                bail!("--jobs is the thread count of the in-process path (--workers 0); with --workers the worker count sets the parallelism");
            }
            let execution = if workers == 0 {
                Execution::InProcess { jobs: jobs.unwrap_or_else(default_jobs), envs: envs_per_worker }
            } else {
                let env_args = sim_workers::worker::env_args(&env, maze_file.as_deref(), physics.map(physics_of));
                Execution::workers(workers, envs_per_worker, env_args, Duration::from_secs_f64(worker_timeout), spin_us.map(Duration::from_micros).unwrap_or_else(|| runtime::rollout::default_spin(workers)))?
            };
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
            eprintln!("{}: {}, scripted expert, {}", spec.name, set_name(set), execution.describe());
            let report = qphil::eval::evaluate_expert(spec, set, &set_name(set), seed, &execution, previous, true)?;
            report.save(&out)?;
            println!("{}; wrote {}", report.summary(), out.display());
            if !report.complete {
                eprintln!("interrupted: {} episodes written; `--resume` runs the rest", report.episodes.len());
                std::process::exit(130);
            }
            Ok(())
        }
    }
}

/// Writes a dataset as `.npz` through a temporary file; returns its size in bytes.
fn save_dataset(data: &Dataset, path: &Path) -> Result<usize> {
    let bytes = data.to_npz_bytes();
    qphil::write_atomically(path, |w| Ok(std::io::Write::write_all(w, &bytes)?))?;
    Ok(bytes.len())
}

fn default_jobs() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

fn dataset_info(file: &Path, as_json: bool) -> Result<()> {
    let d = Dataset::read(file)?;
    let episodes = d.episodes();
    let lengths: Vec<usize> = episodes.iter().map(|e| e.len()).collect();
    let maze = d.metadata.get("maze_grid").and_then(|g| g.as_str()).map(|g| Maze::parse("dataset", g)).transpose().map_err(|e| anyhow::anyhow!("metadata maze_grid: {e}"))?;
    let coverage = maze.as_ref().map(|m| {
        let mut counts = vec![0usize; m.rows() * m.cols()];
        for (i, j) in d.positions().filter_map(|p| m.cell_of(p)) {
            counts[i * m.cols() + j] += 1;
        }
        counts
    });
    let visited = match (&maze, &coverage) {
        (Some(m), Some(c)) => Some(m.free_cells().iter().filter(|&&(i, j)| c[i * m.cols() + j] > 0).count()),
        _ => None,
    };
    if as_json {
        let v = json!({
            "file": file.display().to_string(),
            "transitions": d.len(),
            "episodes": episodes.len(),
            "episode_length_min": lengths.iter().min(),
            "episode_length_max": lengths.iter().max(),
            "obs_dim": d.obs_dim,
            "act_dim": d.act_dim,
            "has_qpos_qvel": d.qpos.is_some(),
            "free_cells_visited": visited,
            "free_cells": maze.as_ref().map(|m| m.free_cells().len()),
            "coverage_per_cell": coverage.as_ref().zip(maze.as_ref()).map(|(c, m)| m.free_cells().iter().map(|&(i, j)| json!({"cell": [i, j], "transitions": c[i * m.cols() + j]})).collect::<Vec<_>>()),
            "metadata": d.metadata,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("file          {}", file.display());
    println!("transitions   {}", d.len());
    println!("episodes      {} (lengths {}-{})", episodes.len(), lengths.iter().min().unwrap_or(&0), lengths.iter().max().unwrap_or(&0));
    println!("obs_dim       {}  act_dim {}  qpos/qvel {}", d.obs_dim, d.act_dim, if d.qpos.is_some() { "yes" } else { "no" });
    println!("metadata      {}", serde_json::to_string(&without_grid(&d.metadata))?);
    if let (Some(m), Some(c)) = (&maze, &coverage) {
        println!("coverage      {} of {} free cells visited; transitions per cell in 1000s (grid rows as in the maze file, row 0 first):", visited.unwrap_or(0), m.free_cells().len());
        for i in 0..m.rows() {
            let row: Vec<String> = (0..m.cols())
                .map(|j| if m.is_wall((i, j)) { "    #".to_string() } else { format!("{:5.1}", c[i * m.cols() + j] as f64 / 1000.0) })
                .collect();
            println!("  {}", row.join(""));
        }
    }
    Ok(())
}

fn without_grid(meta: &serde_json::Value) -> serde_json::Value {
    let mut m = meta.clone();
    if let Some(o) = m.as_object_mut() {
        o.remove("maze_grid");
    }
    m
}

fn set_name(set: TaskSet) -> String {
    match set {
        TaskSet::D4rl { episodes } => format!("d4rl x {episodes}"),
        TaskSet::Ogbench { episodes } => format!("ogbench 5 x {episodes}"),
        TaskSet::Random { count } => format!("random pairs x {count}"),
    }
}

fn maze_row(m: &Maze) -> serde_json::Value {
    let b = m.builtin();
    let (longest, _, _) = m.longest_shortest_path();
    json!({
        "name": m.name(),
        "rows": m.rows(),
        "cols": m.cols(),
        "free_cells": m.free_cells().len(),
        "vertex_cells": m.vertex_cells().len(),
        "longest_shortest_path_cells": longest,
        "independent_cycles": m.independent_cycles(),
        "episode_limit": m.episode_limit(),
        "origin": b.map(|b| b.origin).unwrap_or("user map"),
    })
}

fn mazes(as_json: bool) -> Result<()> {
    let rows: Vec<_> = BUILTIN_MAZES.iter().map(|b| maze_row(&Maze::named(b.name).unwrap())).collect();
    if as_json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!("{:<8} {:>7} {:>5} {:>13} {:>6} {:>6}  origin", "maze", "grid", "free", "longest path", "loops", "limit");
    for r in rows {
        println!(
            "{:<8} {:>7} {:>5} {:>13} {:>6} {:>6}  {}",
            r["name"].as_str().unwrap(),
            format!("{}x{}", r["rows"], r["cols"]),
            r["free_cells"].to_string(),
            r["longest_shortest_path_cells"].to_string(),
            r["independent_cycles"].to_string(),
            r["episode_limit"].to_string(),
            r["origin"].as_str().unwrap()
        );
    }
    Ok(())
}

fn env_info(spec: &EnvSpec, as_json: bool) -> Result<()> {
    let m = &spec.maze;
    let ([x0, y0], [x1, y1]) = m.world_bounds();
    let mut info = maze_row(m);
    let extra = json!({
        "env": spec.name,
        "embodiment": spec.embodiment.prefix(),
        "obs_dim": spec.obs_dim(),
        "act_dim": spec.act_dim(),
        "maze": m.name(),
        "maze_size_m": [x1 - x0, y1 - y0],
        "world_bounds": [[x0, y0], [x1, y1]],
        "physics": spec.physics_name(),
        "timestep": spec.timestep(),
        "frame_skip": spec.frame_skip(),
        "control_dt": (spec.timestep() * spec.frame_skip() as f64 * 1e9).round() / 1e9,
        "episode_limit": spec.episode_limit,
        "success_radius": spec.success_radius,
        "solver_iterations": (spec.embodiment == sim_workers::Embodiment::Ant).then_some(spec.ant.solver_iterations),
        "max_torque": (spec.embodiment == sim_workers::Embodiment::Ant).then_some(spec.ant.max_torque),
        "grid": m.to_text(),
    });
    info.as_object_mut().unwrap().remove("name");
    info.as_object_mut().unwrap().extend(extra.as_object().unwrap().clone());
    if as_json {
        println!("{}", serde_json::to_string_pretty(&info)?);
        return Ok(());
    }
    let keys = [
        "env", "obs_dim", "act_dim", "maze", "rows", "cols", "maze_size_m", "free_cells", "vertex_cells", "longest_shortest_path_cells",
        "independent_cycles", "episode_limit", "success_radius", "physics", "timestep", "frame_skip", "control_dt", "max_torque", "solver_iterations", "origin",
    ];
    for k in keys {
        let v = &info[k];
        if !v.is_null() {
            println!("{k:<28} {}", v.as_str().map(str::to_string).unwrap_or_else(|| v.to_string()));
        }
    }
    print!("{}", m.to_text());
    Ok(())
}

fn render(spec: &EnvSpec, out: &Path, trajectories: &[PathBuf], dataset: Option<&Path>) -> Result<()> {
    let mut pic = Picture::of_maze(&spec.maze);
    if let Some(f) = dataset {
        let d = Dataset::read(f)?;
        if let Some(grid) = d.metadata.get("maze_grid").and_then(|g| g.as_str()) {
            if grid != spec.maze.to_text() {
                bail!("{} was collected on another maze than {} (its metadata's maze_grid differs)", f.display(), spec.name);
            }
        }
        pic.heat_map(&spec.maze, d.positions());
    }
    let mut k = 0;
    for f in trajectories {
        for t in read_trajectories(f)? {
            pic.trajectory(&t, k);
            k += 1;
        }
    }
    pic.save(out)?;
    let (w, h) = pic.size();
    println!("wrote {} ({w} x {h} px, {k} trajectories{})", out.display(), if dataset.is_some() { ", dataset coverage" } else { "" });
    Ok(())
}

/// The small default job, on the medium maze: collect a point-mass dataset with the noisy
/// expert and draw its coverage, then evaluate the noise-free expert over 1,000 random pairs
/// (point mass) and OGBench's 5 tasks (ant) through two simulator worker processes, writing
/// results and pictures.
fn demo(out: &Path, seed: u64) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let t0 = std::time::Instant::now();
    let point = EnvSpec::parse("pointmaze-medium", None, None).map_err(anyhow::Error::msg)?;
    let cfg = CollectConfig { style: Style::Diverse, episodes: 100, steps: 1001, noise: 0.2, seed };
    let data = collect(&point, &cfg, default_jobs(), &|_, _| {}).map_err(anyhow::Error::msg)?;
    let npz = out.join("pointmaze-medium-diverse.npz");
    save_dataset(&data, &npz)?;
    let mut pic = Picture::of_maze(&point.maze);
    pic.heat_map(&point.maze, data.positions());
    let coverage = out.join("pointmaze-medium-coverage.png");
    pic.save(&coverage)?;
    println!("collected {} transitions ({} episodes, noise 0.2) into {}; coverage in {}", data.len(), cfg.episodes, npz.display(), coverage.display());

    let mut summary = vec![json!({"dataset": npz.display().to_string(), "transitions": data.len(), "coverage": coverage.display().to_string()})];
    for (env, set) in [("pointmaze-medium", TaskSet::Random { count: 1000 }), ("antmaze-medium", TaskSet::Ogbench { episodes: 2 })] {
        let spec = Arc::new(EnvSpec::parse(env, None, None).map_err(anyhow::Error::msg)?);
        // Through the runtime: two simulator worker processes of 16 envs.
        let execution = Execution::workers(2, 16, sim_workers::worker::env_args(env, None, None), Duration::from_secs(30), runtime::rollout::default_spin(2))?;
        let report = qphil::eval::evaluate_expert(spec.clone(), set, &set_name(set), seed, &execution, None, false)?;
        if !report.complete {
            bail!("interrupted");
        }
        let json_path = out.join(format!("{env}-expert.json"));
        report.save(&json_path)?;
        let mut pic = Picture::of_maze(&spec.maze);
        // Per episode: the start (blue), the goal (black) and where it ended (green on
        // success, red on failure).
        for e in &report.episodes {
            pic.dot(e.start, 2.0, [31, 119, 180]);
            pic.dot(e.goal, 2.0, [0, 0, 0]);
            let end = [e.final_position[0] as f64, e.final_position[1] as f64];
            pic.dot(end, 3.0, if e.success { [44, 160, 44] } else { [214, 39, 40] });
        }
        let png = out.join(format!("{env}-expert.png"));
        pic.save(&png)?;
        println!("{}; {} and {}", report.summary(), json_path.display(), png.display());
        summary.push(json!({"env": env, "tasks": report.tasks, "success_rate": report.success_rate, "results": json_path.display().to_string(), "picture": png.display().to_string()}));
    }
    let path = out.join("summary.json");
    qphil::write_atomically(&path, |w| Ok(serde_json::to_writer_pretty(w, &summary)?))?;
    println!("wrote {} ({:.0} s in all)", path.display(), t0.elapsed().as_secs_f64());
    Ok(())
}
