//! The learner side of qphil. Today: the neural-network core (`nn`): layers with explicit
//! forward and backward passes on faer, flat parameter buffers, Adam. The QPHIL pipeline
//! (tokenizer, planner, IQL policies) builds on it with the learner issue.

pub mod nn;
