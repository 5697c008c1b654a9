//! `qphil render`: a maze top-down as PNG, with trajectories or a dataset's coverage.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use qphil::eval::Report;
use qphil::render::{read_trajectories, Picture};
use qphil_data::dataset::Dataset;
use sim_workers::EnvSpec;

use super::EnvArgs;

#[derive(Args)]
pub struct RenderArgs {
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
    /// A results.json of `qphil eval`: each episode's start (blue), goal (black) and end
    /// (green on success, red on failure).
    #[arg(long)]
    results: Option<PathBuf>,
    /// A QPHIL tokenizer checkpoint (`tokenizer.safetensors`, or the `qphil train` folder
    /// holding it): the free space coloured by landmark, centroids as dots.
    #[arg(long)]
    tokens: Option<PathBuf>,
    /// With --results and --tokens: also draw the plans of the first N episodes.
    #[arg(long, default_value_t = 0)]
    plans: usize,
}

pub fn run(a: RenderArgs) -> Result<()> {
    let landmarks = match &a.tokens {
        Some(p) => Some(load_landmarks(p)?),
        None => None,
    };
    render(
        &a.env.spec()?,
        &a.out,
        &a.trajectory,
        a.dataset.as_deref(),
        a.results.as_deref(),
        landmarks.as_ref(),
        a.plans,
    )
}

/// The landmarks of a tokenizer checkpoint file, or of the one in a training folder.
pub fn load_landmarks(path: &Path) -> Result<learner::landmarks::Landmarks> {
    let file = if path.is_dir() { path.join("tokenizer.safetensors") } else { path.to_path_buf() };
    let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
    learner::landmarks::Landmarks::from_bytes(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))
}

fn render(
    spec: &EnvSpec,
    out: &Path,
    trajectories: &[PathBuf],
    dataset: Option<&Path>,
    results: Option<&Path>,
    landmarks: Option<&learner::landmarks::Landmarks>,
    plans: usize,
) -> Result<()> {
    let mut pic = Picture::of_maze(&spec.maze);
    if let Some(l) = landmarks {
        pic.tokens(&spec.maze, l);
    }
    if let Some(f) = dataset {
        let d = Dataset::read(f)?;
        if let Some(grid) = d.metadata.get("maze_grid").and_then(|g| g.as_str()) {
            if grid != spec.maze.to_text() {
                bail!(
                    "{} was collected on another maze than {} (its metadata's maze_grid differs)",
                    f.display(),
                    spec.name
                );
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
    let mut episodes = String::new();
    if let Some(f) = results {
        let report = Report::load(f)?;
        if report.env != spec.name {
            bail!("{} holds episodes of {}, not {}", f.display(), report.env, spec.name);
        }
        if let Some(l) = landmarks {
            for (i, e) in report.episodes.iter().filter_map(|e| e.plan.as_ref()).take(plans).enumerate() {
                pic.plan(l, &e.landmarks, i);
            }
        }
        pic.episodes(&report.episodes);
        let successes = report.episodes.iter().filter(|e| e.success).count();
        episodes = format!(", {} episodes ({successes} successes)", report.episodes.len());
    }
    pic.save(out)?;
    let (w, h) = pic.size();
    let tokens = landmarks.map(|l| format!(", {} landmarks", l.map.used())).unwrap_or_default();
    println!(
        "wrote {} ({w} x {h} px, {k} trajectories{}{episodes}{tokens})",
        out.display(),
        if dataset.is_some() { ", dataset coverage" } else { "" }
    );
    Ok(())
}
