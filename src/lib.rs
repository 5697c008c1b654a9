//! The `qphil` command-line program's pieces: rendering, figures, benchmarks and file helpers.

pub mod agents;
pub mod bench;
pub mod eval;
pub mod finetune;
pub mod fuzz;
#[cfg(feature = "hosts")]
pub mod hosts;
pub mod plot;
pub mod progress;
pub mod render;
pub mod sim_worker;

use std::io::BufWriter;
use std::path::Path;

use anyhow::{Context, Result};

/// Writes a file through a temporary name in the same folder, then renames it into place,
/// so a killed run never leaves a half-written file under the final name.
pub fn write_atomically(path: &Path, write: impl FnOnce(&mut BufWriter<std::fs::File>) -> Result<()>) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating folder {}", dir.display()))?;
    qphil_data::files::write_atomically(path, |w| write(w).map_err(|e| std::io::Error::other(format!("{e:#}"))))
        .map_err(anyhow::Error::msg)
}
