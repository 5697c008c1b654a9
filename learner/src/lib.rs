//! The learner side of qphil: the neural-network core (`nn`: layers with explicit forward
//! and backward passes on faer, flat parameter buffers, Adam) and the QPHIL method on it:
//! `quantizer` (landmark tokenizers), `sequences` (landmark sequences, relabelling targets,
//! stitching), `planner` (the GPT over landmarks), `iql` (the goal-conditioned low-level
//! policies), `qphil` (the four training stages and their checkpoints) and `agent` (plan,
//! follow, final approach).

pub mod agent;
pub mod iql;
pub mod nn;
pub mod planner;
pub mod qphil;
pub mod quantizer;
pub mod sequences;
