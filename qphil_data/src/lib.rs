//! qphil's data side, shared by the simulator (which writes datasets) and the learner (which
//! reads and relabels them); it links neither physics nor IPC.
//!
//! - [`rng`]: the project's own seeded generator (xoshiro256**), stable across crate versions.
//! - [`npz`]: NumPy `.npy` / `.npz` writing and reading.
//! - [`dataset`]: the OGBench-style dataset schema and its validation on load.
//! - [`episodes`]: a dataset's rows grouped by episode.
//! - [`files`]: writing a file whole (temporary name, flush, rename).
//! - [`metrics`]: the `metrics.csv` format, written and read.
//! - [`tensorboard`]: TensorBoard event files of a run's `metrics.csv`.
//! - [`relabel`]: goal relabelling as OGBench's `GCDataset` / `HGCDataset` sample it (value
//!   goals from the state itself, its trajectory or anywhere; actor goals; subgoals).

pub mod dataset;
pub mod episodes;
pub mod files;
pub mod metrics;
pub mod npz;
pub mod relabel;
pub mod rng;
pub mod tensorboard;

pub use dataset::Dataset;
pub use episodes::Episodes;
pub use rng::Rng;
