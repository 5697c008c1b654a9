//! Train QPHIL and evaluate it from the Rust API: collect a small point-mass dataset with
//! the noisy expert, train the four stages (short, for the example) into a run folder, and
//! evaluate the agent over 200 random pairs in this process.
//!
//!     cargo run --release --example train_and_evaluate [-- OUT_DIR]

use std::sync::Arc;

use learner::agents::qphil::QphilConfig;
use learner::agents::AgentOverrides;
use learner::run_dir::{TrainObserver, TrainOptions};
use qphil::eval::{EvalRequest, Execution};
use sim_workers::collect::{collect, CollectConfig, Style};
use sim_workers::{EnvSpec, TaskSet};

/// Prints each stage's last status line.
struct Print;

impl TrainObserver for Print {
    fn progress(&mut self, stage: &str, step: usize, total: usize, status: &str) {
        if step == total {
            println!("{stage}: {step}/{total}  {status}");
        }
    }
    fn note(&mut self, stage: &str, line: &str) {
        println!("{stage}: {line}");
    }
}

fn main() -> anyhow::Result<()> {
    let out = std::env::args().nth(1).map_or_else(|| std::env::temp_dir().join("qphil-example-run"), Into::into);
    let spec = Arc::new(EnvSpec::parse("pointmaze-medium", None, None).map_err(anyhow::Error::msg)?);

    // 1. An offline dataset: 200 episodes of 500 steps from the noisy expert.
    let data = collect(
        &spec,
        &CollectConfig { style: Style::Diverse, episodes: 200, steps: 500, noise: 0.2, seed: 100, corner_visits: 0.0 },
        2,
        &|_, _| {},
    )
    .map_err(anyhow::Error::msg)?;
    println!("collected {} transitions", data.len());

    // 2. QPHIL's defaults, shortened; any setting of `qphil train qphil --print-config` can
    //    be changed the same way (or read from TOML with QphilConfig::from_toml).
    let mut config = QphilConfig::default();
    config.tokenizer.vq.steps = 1000;
    config.planner.steps = 300;
    config.landmark_policy.steps = 2000;
    config.goal_policy.iql.steps = 2000;
    let opts = TrainOptions { out: out.clone(), seed: 0, resume: true, only: None, save_every: None };
    learner::agents::qphil::train(&data, &config, &opts, &mut Print).map_err(anyhow::Error::msg)?;

    // 3. Evaluate the run folder as `qphil eval --checkpoint` does, on 2 threads.
    let execution = Execution::InProcess { jobs: 2, envs: 16 };
    let request = EvalRequest::new(spec, TaskSet::Random { count: 200 }, 0, execution);
    let report = qphil::agents::evaluate_checkpoint(request, &out, AgentOverrides::default())?;
    println!("{}", report.summary());
    if let Some(d) = &report.diagnostics {
        println!(
            "plans valid {:.1}%, plan landmarks reached {:.1}%",
            100.0 * d.plan_validity,
            100.0 * d.landmark_reaching
        );
    }
    Ok(())
}
