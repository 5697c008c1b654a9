//! `qphil demo`: the README's main job on the small built-in default.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;
use learner::agents::qphil::QphilConfig;
use learner::agents::AgentOverrides;
use learner::run_dir::TrainOptions;
use qphil::eval::{EvalRequest, Execution};
use qphil::render::Picture;
use serde_json::json;
use sim_workers::collect::{collect, CollectConfig, Style};
use sim_workers::{EnvSpec, TaskSet};

use super::{default_jobs, save_dataset};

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
/// expert, train QPHIL on it, evaluate the agent and the noise-free expert over the same
/// 1,000 random pairs through two simulator worker processes, and draw the token map and
/// the results; the ant expert on OGBench's 5 tasks shows the ant through the same runtime.
fn demo(out: &Path, seed: u64) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let t0 = std::time::Instant::now();
    let env = "pointmaze-medium";
    let point = EnvSpec::parse(env, None, None).map_err(anyhow::Error::msg)?;
    let cfg = CollectConfig { style: Style::Diverse, episodes: 300, steps: 1001, noise: 0.2, seed, corner_visits: 0.0 };
    let data = collect(&point, &cfg, default_jobs(), &|_, _| {}).map_err(anyhow::Error::msg)?;
    let npz = out.join("pointmaze-medium-diverse.npz");
    save_dataset(&data, &npz)?;
    let mut pic = Picture::of_maze(&point.maze);
    pic.heat_map(&point.maze, data.positions());
    let coverage = out.join("pointmaze-medium-coverage.png");
    pic.save(&coverage)?;
    println!(
        "collected {} transitions ({} episodes, noise 0.2) into {}; coverage in {}",
        data.len(),
        cfg.episodes,
        npz.display(),
        coverage.display()
    );

    // QPHIL with its default settings.
    let agent_dir = out.join("qphil-pointmaze-medium");
    let config = QphilConfig::default();
    let opts = TrainOptions { out: agent_dir.clone(), seed, resume: true, only: None, save_every: None };
    let t_train = std::time::Instant::now();
    learner::agents::qphil::train(&data, &config, &opts, &mut super::train::Console::default())
        .map_err(anyhow::Error::msg)?;
    let train_s = t_train.elapsed().as_secs_f64();
    println!("trained QPHIL in {train_s:.0} s into {}", agent_dir.display());
    let landmarks = super::render::load_landmarks(&agent_dir)?;
    let mut pic = Picture::of_maze(&point.maze);
    pic.tokens(&point.maze, &landmarks);
    let token_png = out.join("pointmaze-medium-tokens.png");
    pic.save(&token_png)?;
    let csv = agent_dir.join("metrics.csv");
    let text = std::fs::read_to_string(&csv).with_context(|| format!("cannot read {}", csv.display()))?;
    let curves_png = out.join("pointmaze-medium-curves.png");
    let series = qphil::plot::read_metrics(&text, &csv.display().to_string())?;
    qphil::plot::metrics_figure(&series, "QPHIL on pointmaze-medium: training curves")?.save(&curves_png)?;

    let mut summary = vec![
        json!({"dataset": npz.display().to_string(), "transitions": data.len(), "coverage": coverage.display().to_string(), "tokens": token_png.display().to_string(), "curves": curves_png.display().to_string(), "train_seconds": train_s}),
    ];
    let spec = Arc::new(point.clone());
    let set = TaskSet::Random { count: 1000 };
    let workers = || {
        Execution::workers(
            2,
            16,
            qphil::sim_worker::env_args(env, None, None),
            Duration::from_secs(30),
            runtime::rollout::default_spin(2),
        )
    };
    let request = || -> Result<EvalRequest> { Ok(EvalRequest::new(spec.clone(), set, seed, workers()?)) };
    let qphil_report = qphil::agents::evaluate_checkpoint(request()?, &agent_dir, AgentOverrides::default())?;
    let expert_report = qphil::eval::evaluate_expert(request()?)?;
    for (name, report) in [("qphil", &qphil_report), ("expert", &expert_report)] {
        if !report.complete {
            bail!("interrupted");
        }
        let json_path = out.join(format!("{env}-{name}.json"));
        report.save(&json_path)?;
        let mut pic = Picture::of_maze(&spec.maze);
        if name == "qphil" {
            pic.tokens(&spec.maze, &landmarks);
        }
        pic.episodes(&report.episodes);
        let png = out.join(format!("{env}-{name}.png"));
        pic.save(&png)?;
        println!("{name}: {}; {} and {}", report.summary(), json_path.display(), png.display());
        summary.push(json!({"env": env, "policy": name, "tasks": report.tasks, "success_rate": report.success_rate, "success_ci95": report.success_ci95, "diagnostics": report.diagnostics, "results": json_path.display().to_string(), "picture": png.display().to_string()}));
    }

    let ant = "antmaze-medium";
    let spec = Arc::new(EnvSpec::parse(ant, None, None).map_err(anyhow::Error::msg)?);
    let set = TaskSet::Ogbench { episodes: 2 };
    let execution = Execution::workers(
        2,
        16,
        qphil::sim_worker::env_args(ant, None, None),
        Duration::from_secs(30),
        runtime::rollout::default_spin(2),
    )?;
    let report = qphil::eval::evaluate_expert(EvalRequest::new(spec.clone(), set, seed, execution))?;
    if !report.complete {
        bail!("interrupted");
    }
    let json_path = out.join(format!("{ant}-expert.json"));
    report.save(&json_path)?;
    let mut pic = Picture::of_maze(&spec.maze);
    pic.episodes(&report.episodes);
    let png = out.join(format!("{ant}-expert.png"));
    pic.save(&png)?;
    println!("expert: {}; {} and {}", report.summary(), json_path.display(), png.display());
    summary.push(json!({"env": ant, "policy": "expert", "tasks": report.tasks, "success_rate": report.success_rate, "results": json_path.display().to_string(), "picture": png.display().to_string()}));

    let path = out.join("summary.json");
    qphil::write_atomically(&path, |w| Ok(serde_json::to_writer_pretty(w, &summary)?))?;
    println!("wrote {} ({:.0} s in all)", path.display(), t0.elapsed().as_secs_f64());
    Ok(())
}
