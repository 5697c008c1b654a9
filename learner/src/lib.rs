//! The learner side of qphil: the neural-network core (`nn`: layers with explicit forward
//! and backward passes on faer, flat parameter buffers, Adam) and the agents on it. It links
//! neither the simulator nor the IPC runtime: it reads datasets through `qphil_data`.
//!
//! - [`agents`]: one file per agent kind (its whole config, its training stages), and the
//!   registry that names them.
//! - [`run_dir`]: a training run's folder (stamps, `--resume`, `metrics.csv`, kind file).
//! - [`config`]: settings as TOML, printed with a comment per knob.
//! - QPHIL's pieces: [`quantizer`] (landmark tokenizers: the grid and the VQ-VAE model),
//!   [`tokenizer_training`] (the VQ-VAE's training), [`landmarks`] (tokens on a dataset, the
//!   landmark map, `tokenizer.safetensors`), [`sequences`] (landmark sequences,
//!   relabelling targets, stitching), [`landmark_relabel`] (the landmark policy's batches),
//!   [`planner`] (the GPT over landmarks), [`navigation`] (plan, follow, final approach).
//! - [`finetune`]: QPHIL's online fine-tuning, the learner's half (replay, mixed batches,
//!   snapshots, training state).
//! - [`iql`]: goal-conditioned implicit Q-learning, each loss a function with its metrics.

pub mod agents;
pub mod config;
pub mod finetune;
pub mod iql;
pub mod landmark_relabel;
pub mod landmarks;
pub mod navigation;
pub mod nn;
pub mod planner;
pub mod quantizer;
pub mod run_dir;
pub mod sequences;
pub mod tokenizer_training;
