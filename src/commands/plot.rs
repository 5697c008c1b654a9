//! `qphil plot`: training curves from `metrics.csv`, success rates from `results.json` files.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Subcommand;
use qphil::plot::{metrics_figure, read_metrics, success_curves, success_figure, SuccessRow, SuccessSeries};

#[derive(Subcommand)]
pub enum PlotCommand {
    /// Training curves of a run: one panel per stage and metric (x: the step).
    Metrics {
        /// A run folder's metrics.csv (or the folder).
        csv: PathBuf,
        /// Only the metrics whose `stage/metric` name contains one of these (comma-separated).
        #[arg(long, value_delimiter = ',')]
        only: Vec<String>,
        /// Output PNG file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Success rates with their 95% intervals, one row per results.json.
    Results {
        /// `qphil eval` results files.
        #[arg(required = true)]
        results: Vec<PathBuf>,
        /// A label per file (comma-separated; default: the file names).
        #[arg(long, value_delimiter = ',')]
        labels: Vec<String>,
        /// The figure's title.
        #[arg(long, default_value = "success rate")]
        title: String,
        /// Output PNG file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Success against online env steps of `qphil finetune` runs, one curve per folder, each
    /// evaluation with its 95% interval.
    Finetune {
        /// `qphil finetune` output folders.
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// A label per folder (comma-separated; default: the folder names).
        #[arg(long, value_delimiter = ',')]
        labels: Vec<String>,
        /// The figure's title.
        #[arg(long, default_value = "fine-tuning")]
        title: String,
        /// Output PNG file.
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(command: PlotCommand) -> Result<()> {
    match command {
        PlotCommand::Metrics { csv, only, out } => {
            let csv = if csv.is_dir() { csv.join("metrics.csv") } else { csv };
            let text = std::fs::read_to_string(&csv).with_context(|| format!("cannot read {}", csv.display()))?;
            let mut series = read_metrics(&text, &csv.display().to_string())?;
            if !only.is_empty() {
                series.retain(|s| only.iter().any(|o| format!("{}/{}", s.stage, s.metric).contains(o.as_str())));
                if series.is_empty() {
                    bail!("no metric of {} matches --only {}", csv.display(), only.join(","));
                }
            }
            let title = csv.parent().map_or_else(String::new, |p| p.display().to_string());
            let figure = metrics_figure(&series, &title)?;
            figure.save(&out)?;
            println!("{} curves, {}x{} px; wrote {}", series.len(), figure.width, figure.height, out.display());
        }
        PlotCommand::Results { results, labels, title, out } => {
            let rows = labelled(&results, &labels, "results files", SuccessRow::of_results)?;
            let figure = success_figure(&rows, &title)?;
            figure.save(&out)?;
            println!("{} runs, {}x{} px; wrote {}", rows.len(), figure.width, figure.height, out.display());
        }
        PlotCommand::Finetune { runs, labels, title, out } => {
            let series = labelled(&runs, &labels, "folders", SuccessSeries::of_finetune)?;
            let figure = success_curves(&series, 0.0, "online env steps", &title)?;
            figure.save(&out)?;
            println!("{} runs, {}x{} px; wrote {}", series.len(), figure.width, figure.height, out.display());
        }
    }
    Ok(())
}

/// Reads each of `paths` with its `--labels` entry (none: the reader's default label); a
/// label count other than the paths' is an error naming both.
fn labelled<T>(
    paths: &[PathBuf],
    labels: &[String],
    what: &str,
    read: impl Fn(&std::path::Path, Option<&str>) -> Result<T>,
) -> Result<Vec<T>> {
    if !labels.is_empty() && labels.len() != paths.len() {
        bail!("--labels gives {} labels for {} {what}", labels.len(), paths.len());
    }
    paths.iter().enumerate().map(|(k, p)| read(p, labels.get(k).map(String::as_str))).collect()
}
