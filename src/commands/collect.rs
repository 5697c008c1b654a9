//! `qphil collect`: an offline dataset from the noisy scripted expert.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, ValueEnum};
use sim_workers::collect::{collect, CollectConfig, Style};

use super::{default_jobs, save_dataset, EnvArgs};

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

#[derive(Args)]
pub struct CollectArgs {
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
    /// Expected excursions of the expert onto a convex wall corner per 1,000 steps: it walks
    /// to a corner of its cell whose diagonal cell is a wall, pushes for 100 steps, then
    /// resumes toward its goal, so the data holds an ant hooked on a corner and the way off
    /// it. 0: none (the datasets of before).
    #[arg(long, default_value_t = 0.0)]
    corner_visits: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Threads (default: all cores). The file does not depend on it.
    #[arg(long)]
    jobs: Option<usize>,
    /// Output .npz file (written to a temporary name, then renamed).
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: CollectArgs) -> Result<()> {
    let CollectArgs { env, style, episodes, steps, noise, corner_visits, seed, jobs, out } = a;

    let spec = env.spec()?;
    let style = match style {
        StyleArg::Diverse => Style::Diverse,
        StyleArg::Play => Style::Play,
        StyleArg::Navigate => Style::Navigate,
        StyleArg::Stitch => Style::Stitch,
    };
    let (de, ds) = style.default_size(spec.maze.name());
    let cfg = CollectConfig {
        style,
        episodes: episodes.unwrap_or(de),
        steps: steps.unwrap_or(ds),
        noise,
        seed,
        corner_visits,
    };
    let jobs = jobs.unwrap_or_else(default_jobs);
    eprintln!(
        "{} {}: {} episodes x {} steps, noise {}, seed {}, {jobs} threads{}",
        spec.name,
        style.name(),
        cfg.episodes,
        cfg.steps,
        noise,
        seed,
        if corner_visits > 0.0 { format!(", {corner_visits} corner visits per 1,000 steps") } else { String::new() }
    );
    let line = qphil::progress::ProgressLine::new();
    let data = collect(&spec, &cfg, jobs, &|done, total| {
        let rate = (done * cfg.steps) as f64 / line.elapsed().max(1e-9);
        line.update("episodes", done, total, &format!("{rate:.0} transitions/s"));
    })
    .map_err(anyhow::Error::msg)?;
    let bytes = save_dataset(&data, &out)?;
    println!(
        "wrote {} ({} transitions, {} episodes, {:.1} MB) in {:.0}s",
        out.display(),
        data.len(),
        cfg.episodes,
        bytes as f64 / 1e6,
        line.elapsed()
    );
    Ok(())
}
