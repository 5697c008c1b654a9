//! `qphil demo`: the README's main job on the small built-in default.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;
use qphil::eval::Execution;
use qphil::render::Picture;
use serde_json::json;
use sim_workers::collect::{collect, CollectConfig, Style};
use sim_workers::{EnvSpec, TaskSet};

use super::{default_jobs, save_dataset, set_name};

#[derive(Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "qphil-demo")]
    out: PathBuf,
    /// Seed of tasks and actions.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(a: DemoArgs) -> Result<()> {
    demo(&a.out, a.seed)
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
        pic.episodes(&report.episodes);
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
