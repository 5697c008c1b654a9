//! The learner side of qphil: the neural-network core (`nn`): layers with explicit forward
//! and backward passes on faer, flat parameter buffers, Adam; and the first pieces of the
//! QPHIL pipeline (`sequences`: landmark-token sequences, relabelling targets, stitching).
//! The tokenizer, planner and IQL policies build on them with the learner issue.

pub mod nn;
pub mod quantizer;
pub mod sequences;
