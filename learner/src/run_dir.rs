//! A training run's folder, the same for every agent kind:
//!
//! - `agent.json`: the agent's kind (`{"kind": "qphil"}`); a folder without it is QPHIL's
//!   (folders written before the file existed);
//! - `config.toml`: every setting of the run;
//! - per stage, `STAGE.safetensors` and its stamp `STAGE.settings.json`: what the checkpoint
//!   was trained from (a fingerprint of the dataset's contents, the seed, the stage's
//!   settings), so `--resume` keeps exactly the stages that would be trained again the same;
//! - `metrics.csv`: `stage,step,metric,value`, the stages' rows in stage order, rebuilt whole
//!   from each stage's `STAGE.metrics.csv` (saved with its checkpoint) whenever a stage is
//!   saved, and its TensorBoard copy `events.out.tfevents.qphil` (tags `STAGE/METRIC`);
//! - with `--save-every N`, `steps-N/`, `steps-2N/`, ...: run folders of the checkpoints at
//!   those steps, for learning curves. A stage saves its own; `agent.json`, `config.toml` and
//!   the stages this run has already finished (such as QPHIL's tokenizer and planner) are
//!   copied in with it, so a one-stage run's folder is evaluable while training goes on (or
//!   after it was killed); the stages without one there are copied in when training ends.
//!
//! Every file is written whole (temporary name, flush, rename). An agent's training code
//! names its stages in order; `--stage NAME` reruns one (the stages before it must be in the
//! folder), `--resume` keeps what matches.

use std::path::{Path, PathBuf};

use qphil_data::dataset::Dataset;
use qphil_data::files::save_atomically;
use qphil_data::metrics;

/// The file naming a folder's agent kind.
pub const KIND_FILE: &str = "agent.json";

/// The kind of a folder written before [`KIND_FILE`] existed.
pub const DEFAULT_KIND: &str = "qphil";

/// How to run a training: where, with which seed, what to keep.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub out: PathBuf,
    pub seed: u64,
    /// Keep the stages trained from the same data, seed and settings.
    pub resume: bool,
    /// Rerun this stage alone (by name).
    pub only: Option<String>,
    /// Also save each stage's checkpoint every this many of its steps, as run folders
    /// `steps-N/` that evaluation reads (learning curves).
    pub save_every: Option<usize>,
}

/// What the caller sees of a run: progress per stage and notes (counts, skips).
pub trait TrainObserver {
    /// `step` of `total` done; each training stage first reports step 0 as it starts its
    /// updates, so the time per step is measured from there.
    fn progress(&mut self, stage: &str, step: usize, total: usize, status: &str);
    fn note(&mut self, stage: &str, line: &str);
}

/// The kind recorded in `dir` ([`DEFAULT_KIND`] when the folder has no [`KIND_FILE`]).
pub fn kind_of(dir: &Path) -> Result<String, String> {
    let path = dir.join(KIND_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(DEFAULT_KIND.into()),
        Err(e) => return Err(format!("{}: {e}", path.display())),
    };
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("{}: not JSON: {e}", path.display()))?;
    v.get("kind")
        .and_then(|k| k.as_str())
        .map(str::to_string)
        .ok_or_else(|| format!("{}: no \"kind\" string", path.display()))
}

/// A fingerprint of a dataset's contents (FNV-1a over its observations, actions and
/// terminals, and its row count), so that a checkpoint is kept only for the data it was
/// trained on.
pub fn fingerprint(dataset: &Dataset) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in dataset.observations.iter().chain(&dataset.actions).chain(&dataset.terminals) {
        for b in v.to_bits().to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    format!("{h:016x}:{}", dataset.len())
}

/// One open run folder: its stages in order, the data's fingerprint and the options.
#[derive(Debug)]
pub struct RunDir {
    dir: PathBuf,
    stages: Vec<&'static str>,
    data: String,
    seed: u64,
    resume: bool,
    only: Option<usize>,
    save_every: Option<usize>,
    /// The stages whose checkpoint in the folder is this run's final one (saved or kept).
    finished: std::sync::Mutex<Vec<bool>>,
    /// Serialises the rebuilds of `metrics.csv` (stages save from their own threads).
    metrics_lock: std::sync::Mutex<()>,
}

impl RunDir {
    /// Opens `opts.out` for a run of `kind` with `stages` (in order) on `dataset`: creates
    /// the folder, refuses one that holds checkpoints unless resuming or rerunning a stage,
    /// refuses one of another kind, and writes `agent.json` and `config.toml`.
    pub fn open(
        opts: &TrainOptions,
        kind: &str,
        stages: &[&'static str],
        dataset: &Dataset,
        config_toml: &str,
    ) -> Result<RunDir, String> {
        let only = match &opts.only {
            None => None,
            Some(name) => Some(
                stages
                    .iter()
                    .position(|s| s == name)
                    .ok_or_else(|| format!("stage `{name}`: expected {}", stages.join(", ")))?,
            ),
        };
        let dir = &opts.out;
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let has_checkpoints = stages.iter().any(|s| dir.join(format!("{s}.safetensors")).exists());
        if has_checkpoints {
            let found = kind_of(dir)?;
            if found != kind {
                return Err(format!(
                    "{} holds a `{found}` run; this is a `{kind}` run: choose another --out",
                    dir.display()
                ));
            }
            if !opts.resume && only.is_none() {
                return Err(format!(
                    "{} already holds checkpoints: pass --resume to keep them, --stage to rerun one, or choose another --out",
                    dir.display()
                ));
            }
        }
        let v = serde_json::json!({ "kind": kind });
        save_atomically(&dir.join(KIND_FILE), format!("{v}\n").as_bytes())?;
        save_atomically(&dir.join("config.toml"), config_toml.as_bytes())?;
        Ok(RunDir {
            dir: dir.clone(),
            stages: stages.to_vec(),
            data: fingerprint(dataset),
            seed: opts.seed,
            resume: opts.resume,
            only,
            save_every: opts.save_every.filter(|&n| n > 0),
            finished: std::sync::Mutex::new(vec![false; stages.len()]),
            metrics_lock: std::sync::Mutex::new(()),
        })
    }

    fn index(&self, stage: &str) -> usize {
        self.stages
            .iter()
            .position(|s| *s == stage)
            .unwrap_or_else(|| panic!("stage `{stage}` is not one of this run's"))
    }

    fn checkpoint(&self, stage: &str) -> PathBuf {
        self.dir.join(format!("{stage}.safetensors"))
    }

    fn stamp_file(&self, stage: &str) -> PathBuf {
        self.dir.join(format!("{stage}.settings.json"))
    }

    /// What a stage's checkpoint is trained from: the dataset, the seed, its settings.
    fn stamp(&self, settings: &serde_json::Value) -> serde_json::Value {
        serde_json::json!({"dataset": self.data, "seed": self.seed, "settings": settings})
    }

    /// The stage's earlier checkpoint when it is to be kept: resuming or rerunning another
    /// stage, and it was trained from this data, seed and `settings`. Rerunning a later
    /// stage without it is an error. `note` is told when a checkpoint is kept.
    pub fn reuse(
        &self,
        stage: &str,
        settings: &serde_json::Value,
        note: impl FnOnce(&str),
    ) -> Result<Option<Vec<u8>>, String> {
        let k = self.index(stage);
        if self.only == Some(k) || (self.only.is_none() && !self.resume) {
            return Ok(None);
        }
        let want = self.stamp(settings);
        let have: Option<serde_json::Value> =
            std::fs::read(self.stamp_file(stage)).ok().and_then(|b| serde_json::from_slice(&b).ok());
        let found = if have.as_ref() == Some(&want) { std::fs::read(self.checkpoint(stage)).ok() } else { None };
        if found.is_none() && self.only.is_some_and(|o| o > k) {
            return Err(format!(
                "stage {stage} has no checkpoint trained with these settings in {}: train it first",
                self.dir.display()
            ));
        }
        if found.is_some() {
            self.finish(k);
            note("kept from an earlier run");
        }
        Ok(found)
    }

    /// Whether this run may keep earlier checkpoints (`--resume`, or one stage rerun).
    pub fn resumes(&self) -> bool {
        self.resume || self.only.is_some()
    }

    /// Rewrites a kept stage's checkpoint alone (its stamp and metrics stay): for a
    /// checkpoint brought up to date without retraining.
    pub fn replace_checkpoint(&self, stage: &str, bytes: &[u8]) -> Result<(), String> {
        self.index(stage);
        save_atomically(&self.checkpoint(stage), bytes)
    }

    fn finish(&self, k: usize) {
        self.finished.lock().unwrap_or_else(|e| e.into_inner())[k] = true;
    }

    fn stage_metrics_file(&self, stage: &str) -> PathBuf {
        self.dir.join(format!("{stage}.metrics.csv"))
    }

    /// Saves a stage: its metric rows (`STAGE.metrics.csv`), its checkpoint, then its stamp,
    /// each whole, so a stage whose stamp exists has all three (a run killed at any moment
    /// keeps only whole stages); then rebuilds `metrics.csv`.
    pub fn save(&self, stage: &str, settings: &serde_json::Value, bytes: &[u8], rows: &Rows) -> Result<(), String> {
        self.index(stage);
        save_atomically(&self.stage_metrics_file(stage), rows.to_csv(stage).as_bytes())?;
        save_atomically(&self.checkpoint(stage), bytes)?;
        save_atomically(&self.stamp_file(stage), self.stamp(settings).to_string().as_bytes())?;
        self.finish(self.index(stage));
        self.write_metrics()
    }

    /// Rebuilds `metrics.csv` whole from the stages' own files, in stage order (a stage
    /// saved before those files existed keeps its rows of the old `metrics.csv`), and its
    /// TensorBoard copy.
    pub fn write_metrics(&self) -> Result<(), String> {
        let _one_at_a_time = self.metrics_lock.lock().unwrap_or_else(|e| e.into_inner());
        let path = self.dir.join("metrics.csv");
        let old = std::fs::read_to_string(&path).unwrap_or_default();
        let mut text = String::from(metrics::HEADER);
        for stage in &self.stages {
            match std::fs::read_to_string(self.stage_metrics_file(stage)) {
                Ok(own) => text.extend(own.lines().skip(1).map(|l| format!("{l}\n"))),
                Err(_) => text.extend(
                    old.lines().skip(1).filter(|l| l.split(',').next() == Some(stage)).map(|l| format!("{l}\n")),
                ),
            }
        }
        save_atomically(&path, text.as_bytes())?;
        qphil_data::tensorboard::write_run_events(&self.dir, &text)
    }

    /// The training of a one-stage kind after its setup: `steps` calls of `update` on
    /// `agent`, a progress line (`status` of the metrics) and a `metrics.csv` row every
    /// fiftieth of the run and at its end, the `--save-every` snapshots; then the stage's
    /// checkpoint (`to_bytes`), its metrics and the snapshot folders.
    #[allow(clippy::too_many_arguments)]
    pub fn train_stage<A>(
        &self,
        stage: &str,
        settings: &serde_json::Value,
        steps: usize,
        agent: &mut A,
        observer: &mut (dyn TrainObserver + Send),
        mut update: impl FnMut(&mut A) -> Metrics,
        status: impl Fn(&Metrics) -> String,
        to_bytes: impl Fn(&A) -> Vec<u8>,
    ) -> Result<(), String> {
        let mut rows = Rows::default();
        let every = (steps / 50).max(1);
        observer.progress(stage, 0, steps, "started");
        for step in 1..=steps {
            let metrics = update(agent);
            if step % every == 0 || step == steps {
                observer.progress(stage, step, steps, &status(&metrics));
                rows.extend(step, &metrics);
            }
            self.snapshot(stage, step, steps, || to_bytes(agent))?;
        }
        self.save(stage, settings, &to_bytes(agent), &rows)?;
        self.finish_snapshots()
    }

    /// Saves `bytes()` as `steps-STEP/STAGE.safetensors` when `step` is a multiple of
    /// `--save-every` (and not the stage's last step, which is the folder's own checkpoint),
    /// with `agent.json`, `config.toml` and the checkpoints of the stages already finished.
    pub fn snapshot(
        &self,
        stage: &str,
        step: usize,
        last: usize,
        bytes: impl FnOnce() -> Vec<u8>,
    ) -> Result<(), String> {
        match self.save_every {
            Some(n) if step.is_multiple_of(n) && step < last => {
                let folder = self.dir.join(format!("steps-{step}"));
                std::fs::create_dir_all(&folder).map_err(|e| format!("{}: {e}", folder.display()))?;
                // Copied under the lock: stages side by side (QPHIL's two policies) snapshot
                // the same folders, and two writers of one file would share its temporary.
                let finished = self.finished.lock().unwrap_or_else(|e| e.into_inner());
                let done = self.stages.iter().zip(finished.iter()).filter(|(_, f)| **f).map(|(s, _)| *s);
                self.copy_missing(&folder, done)?;
                drop(finished);
                save_atomically(&folder.join(format!("{stage}.safetensors")), &bytes())
            }
            _ => Ok(()),
        }
    }

    /// Completes every `steps-N/` folder with `agent.json`, `config.toml` and the final
    /// checkpoints of the stages it has none of; call once every stage is saved.
    pub fn finish_snapshots(&self) -> Result<(), String> {
        if self.save_every.is_none() {
            return Ok(());
        }
        let entries = std::fs::read_dir(&self.dir).map_err(|e| format!("{}: {e}", self.dir.display()))?;
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("steps-") && e.path().is_dir() {
                self.copy_missing(&e.path(), self.stages.iter().copied())?;
            }
        }
        Ok(())
    }

    /// Copies `agent.json`, `config.toml` and the checkpoints of `stages` from the run's
    /// folder into the snapshot folder `to`, each that `to` lacks.
    fn copy_missing<'a>(&self, to: &Path, stages: impl Iterator<Item = &'a str>) -> Result<(), String> {
        let files = [KIND_FILE.to_string(), "config.toml".to_string()].into_iter();
        for f in files.chain(stages.map(|s| format!("{s}.safetensors"))) {
            let (from, to) = (self.dir.join(&f), to.join(&f));
            if !to.exists() && from.exists() {
                let bytes = std::fs::read(&from).map_err(|e| format!("{}: {e}", from.display()))?;
                save_atomically(&to, &bytes)?;
            }
        }
        Ok(())
    }
}

/// One stage's metric rows, saved with its checkpoint ([`RunDir::save`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Rows(pub Vec<(usize, &'static str, f64)>);

impl Rows {
    /// The rows as `metrics.csv` lines of `stage`, under the header.
    pub fn to_csv(&self, stage: &str) -> String {
        let mut text = String::from(metrics::HEADER);
        for (step, metric, value) in &self.0 {
            text.push_str(&metrics::line(stage, step, metric, *value));
        }
        text
    }

    pub fn add(&mut self, step: usize, name: &'static str, value: f64) {
        self.0.push((step, name, value));
    }

    /// Every `(name, value)` of one step's metrics.
    pub fn extend(&mut self, step: usize, metrics: &[(&'static str, f64)]) {
        self.0.extend(metrics.iter().map(|&(name, v)| (step, name, v)));
    }
}

/// One step's metrics of a loss or a stage: `(name, value)`, names like `value/loss`.
pub type Metrics = Vec<(&'static str, f64)>;

/// The value of metric `name` in `metrics` (NaN when it is not there), for progress lines.
pub fn metric(metrics: &[(&'static str, f64)], name: &str) -> f64 {
    metrics.iter().find(|(n, _)| *n == name).map_or(f64::NAN, |m| m.1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Dataset {
        Dataset {
            obs_dim: 2,
            act_dim: 1,
            observations: vec![0.0, 0.0, 1.0, 0.0],
            actions: vec![1.0, 1.0],
            terminals: vec![0.0, 1.0],
            goals: vec![0.0; 4],
            qpos: None,
            qvel: None,
            metadata: serde_json::json!({}),
        }
    }

    fn opts(dir: &Path, resume: bool, only: Option<&str>) -> TrainOptions {
        TrainOptions { out: dir.to_path_buf(), seed: 3, resume, only: only.map(str::to_string), save_every: None }
    }

    #[test]
    fn stages_are_kept_only_for_the_same_data_seed_and_settings() {
        let dir = std::env::temp_dir().join(format!("qphil-run-dir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (d, stages) = (tiny(), ["first", "second"]);
        let s1 = serde_json::json!({"steps": 1});
        let run = RunDir::open(&opts(&dir, false, None), "gcbc", &stages, &d, "x = 1\n").unwrap();
        assert_eq!(run.reuse("first", &s1, |_| panic!("a fresh run keeps nothing")).unwrap(), None);
        run.save("first", &s1, b"weights", &Rows::default()).unwrap();
        assert_eq!(kind_of(&dir).unwrap(), "gcbc");
        // A fresh run into a folder with checkpoints is refused; so is another kind.
        assert!(RunDir::open(&opts(&dir, false, None), "gcbc", &stages, &d, "").unwrap_err().contains("--resume"));
        assert!(RunDir::open(&opts(&dir, true, None), "hiql", &stages, &d, "").unwrap_err().contains("`gcbc` run"));
        let run = RunDir::open(&opts(&dir, true, None), "gcbc", &stages, &d, "").unwrap();
        let mut kept = false;
        assert_eq!(run.reuse("first", &s1, |_| kept = true).unwrap().as_deref(), Some(&b"weights"[..]));
        assert!(kept);
        assert_eq!(run.reuse("first", &serde_json::json!({"steps": 2}), |_| ()).unwrap(), None, "other settings");
        // Rerunning the second stage needs the first; rerunning the first retrains it.
        let run = RunDir::open(&opts(&dir, false, Some("second")), "gcbc", &stages, &d, "").unwrap();
        assert!(run.reuse("first", &s1, |_| ()).unwrap().is_some());
        assert!(run.reuse("first", &serde_json::json!({"steps": 9}), |_| ()).unwrap_err().contains("train it first"));
        assert_eq!(run.reuse("second", &s1, |_| ()).unwrap(), None);
        assert!(RunDir::open(&opts(&dir, false, Some("third")), "gcbc", &stages, &d, "")
            .unwrap_err()
            .contains("first, second"));
        // Other data: nothing kept.
        let mut other = tiny();
        other.actions[0] = -1.0;
        let run = RunDir::open(&opts(&dir, true, None), "gcbc", &stages, &other, "").unwrap();
        assert_eq!(run.reuse("first", &s1, |_| ()).unwrap(), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn metrics_csv_holds_the_saved_stages_in_stage_order_whatever_was_interrupted() {
        let dir = std::env::temp_dir().join(format!("qphil-run-metrics-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (d, stages, s1) = (tiny(), ["first", "second", "third"], serde_json::json!({}));
        let rows = |v: f64| Rows(vec![(1, "loss", v), (2, "loss", v / 2.0)]);
        let metrics = || std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        // Uninterrupted: the three stages, saved out of order (side by side, as QPHIL's).
        let run = RunDir::open(&opts(&dir, false, None), "qphil", &stages, &d, "").unwrap();
        for (stage, v) in [("third", 3.0), ("first", 1.0), ("second", 2.0)] {
            run.save(stage, &s1, b"w", &rows(v)).unwrap();
        }
        let whole = metrics();
        assert_eq!(whole.lines().next(), Some("stage,step,metric,value"));
        let order: Vec<&str> = whole.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
        assert_eq!(order, ["first", "first", "second", "second", "third", "third"]);
        // Killed after `third` was saved and before the others: the resumed run keeps `third`
        // and its rows, trains the others, and ends with the same metrics.csv.
        std::fs::remove_dir_all(&dir).unwrap();
        let run = RunDir::open(&opts(&dir, false, None), "qphil", &stages, &d, "").unwrap();
        run.save("third", &s1, b"w", &rows(3.0)).unwrap();
        let run = RunDir::open(&opts(&dir, true, None), "qphil", &stages, &d, "").unwrap();
        assert!(run.reuse("third", &s1, |_| ()).unwrap().is_some());
        for (stage, v) in [("first", 1.0), ("second", 2.0)] {
            assert!(run.reuse(stage, &s1, |_| ()).unwrap().is_none());
            run.save(stage, &s1, b"w", &rows(v)).unwrap();
        }
        assert_eq!(metrics(), whole);
        // Rerunning a stage replaces its rows; a folder from before the per-stage files
        // keeps the rows its metrics.csv has for the stages it does not retrain.
        let run = RunDir::open(&opts(&dir, false, Some("second")), "qphil", &stages, &d, "").unwrap();
        run.save("second", &s1, b"w", &rows(2.0)).unwrap();
        assert_eq!(metrics(), whole);
        std::fs::remove_file(dir.join("first.metrics.csv")).unwrap();
        run.save("second", &s1, b"w", &rows(2.0)).unwrap();
        assert_eq!(metrics(), whole);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_snapshot_folder_holds_the_run_files_and_the_finished_stages_at_once() {
        let dir = std::env::temp_dir().join(format!("qphil-run-snap-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (d, stages, s1) = (tiny(), ["first", "second", "third"], serde_json::json!({}));
        let snap = dir.join("steps-2");
        let has = |f: &str| snap.join(f).exists();
        // An earlier run left `third`; this run trains it again with other settings.
        let run = RunDir::open(&opts(&dir, false, None), "qphil", &stages, &d, "x = 1\n").unwrap();
        run.save("third", &serde_json::json!({"old": 1}), b"stale", &Rows::default()).unwrap();
        let every = TrainOptions { save_every: Some(2), ..opts(&dir, true, None) };
        let run = RunDir::open(&every, "qphil", &stages, &d, "x = 1\n").unwrap();
        assert!(run.reuse("third", &s1, |_| ()).unwrap().is_none());
        run.save("first", &s1, b"first's", &Rows::default()).unwrap();
        run.snapshot("second", 1, 4, || panic!("step 1 is no multiple of 2")).unwrap();
        run.snapshot("second", 2, 4, || b"second at 2".to_vec()).unwrap();
        // Evaluable now: the run's files and the finished first stage, not the stale third.
        assert!(has(KIND_FILE) && has("config.toml"));
        assert_eq!(std::fs::read(snap.join("first.safetensors")).unwrap(), b"first's");
        assert_eq!(std::fs::read(snap.join("second.safetensors")).unwrap(), b"second at 2");
        assert!(!has("third.safetensors"), "a stage still training was copied in");
        run.snapshot("second", 4, 4, || panic!("the last step is the folder's own")).unwrap();
        run.save("second", &s1, b"second's", &Rows::default()).unwrap();
        run.save("third", &s1, b"third's", &Rows::default()).unwrap();
        run.finish_snapshots().unwrap();
        assert_eq!(std::fs::read(snap.join("second.safetensors")).unwrap(), b"second at 2");
        assert_eq!(std::fs::read(snap.join("third.safetensors")).unwrap(), b"third's");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_folder_without_a_kind_file_is_qphil() {
        let dir = std::env::temp_dir().join(format!("qphil-run-kind-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(kind_of(&dir).unwrap(), "qphil");
        RunDir::open(&opts(&dir, false, None), "qphil", &["a"], &tiny(), "").unwrap();
        assert_eq!(std::fs::read_to_string(dir.join(KIND_FILE)).unwrap(), "{\"kind\":\"qphil\"}\n");
        std::fs::write(dir.join(KIND_FILE), "{\"nokind\": 1}").unwrap();
        assert!(kind_of(&dir).unwrap_err().contains("no \"kind\""));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
