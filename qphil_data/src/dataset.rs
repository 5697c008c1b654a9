//! Offline datasets in OGBench's `.npz` layout, with validation on load.
//!
//! Keys: `observations` float32 [N, obs_dim], `actions` float32 [N, act_dim], `terminals`
//! float32 [N] (1 at each episode's last step, 0 elsewhere), `goals` float32 [N, 2] (the
//! goal the expert walked toward at that step), `qpos` float32 [N, 15] and `qvel` float32
//! [N, 14] for the ant (qphil's qpos carries the canonical quaternion, qw >= 0), and
//! `metadata`, a unicode string holding JSON (env id, maze grid, physics variant, style,
//! noise, seed, generator version, ...). Row t of an episode is the state before action t.

use std::ops::Range;
use std::path::Path;

use crate::npz::{read_npz, write_npz, NpyArray, NpyData, NpzError};

/// A dataset in memory, flat row-major buffers.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub terminals: Vec<f32>,
    pub goals: Vec<f32>,
    /// Ant only: [N, 15] and [N, 14].
    pub qpos: Option<Vec<f32>>,
    pub qvel: Option<Vec<f32>>,
    pub metadata: serde_json::Value,
}

/// Why a dataset file was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path}: {source}")]
    Npz { path: String, source: NpzError },
    #[error("{path}: key `{key}`: {message}")]
    Key { path: String, key: String, message: String },
}

impl Dataset {
    /// Transitions (rows).
    pub fn len(&self) -> usize {
        self.terminals.len()
    }
    pub fn is_empty(&self) -> bool {
        self.terminals.is_empty()
    }

    /// Row ranges of the episodes, in order.
    pub fn episodes(&self) -> Vec<Range<usize>> {
        let mut out = Vec::new();
        let mut start = 0;
        for (i, &t) in self.terminals.iter().enumerate() {
            if t != 0.0 {
                out.push(start..i + 1);
                start = i + 1;
            }
        }
        out
    }

    pub fn observation(&self, row: usize) -> &[f32] {
        &self.observations[row * self.obs_dim..(row + 1) * self.obs_dim]
    }

    /// The planar position (x, y) of every row: the first two observation entries.
    pub fn positions(&self) -> impl Iterator<Item = [f64; 2]> + '_ {
        self.observations.chunks_exact(self.obs_dim).map(|o| [o[0] as f64, o[1] as f64])
    }

    /// The arrays in file order.
    fn arrays(&self) -> Vec<(&'static str, NpyArray)> {
        let n = self.len();
        let mut v = vec![
            ("observations", NpyArray::f32(vec![n, self.obs_dim], self.observations.clone())),
            ("actions", NpyArray::f32(vec![n, self.act_dim], self.actions.clone())),
            ("terminals", NpyArray::f32(vec![n], self.terminals.clone())),
            ("goals", NpyArray::f32(vec![n, 2], self.goals.clone())),
        ];
        if let (Some(qp), Some(qv)) = (&self.qpos, &self.qvel) {
            v.push(("qpos", NpyArray::f32(vec![n, qp.len() / n.max(1)], qp.clone())));
            v.push(("qvel", NpyArray::f32(vec![n, qv.len() / n.max(1)], qv.clone())));
        }
        v.push(("metadata", NpyArray::string(&self.metadata.to_string())));
        v
    }

    /// The `.npz` bytes.
    pub fn to_npz_bytes(&self) -> Vec<u8> {
        let arrays = self.arrays();
        let refs: Vec<(&str, &NpyArray)> = arrays.iter().map(|(k, a)| (*k, a)).collect();
        let mut out = Vec::new();
        write_npz(&mut out, &refs).expect("writing to memory");
        out
    }

    /// Reads and validates a dataset file.
    pub fn read(path: &Path) -> Result<Dataset, DatasetError> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| DatasetError::Io { path: p.clone(), message: e.to_string() })?;
        Dataset::from_npz_bytes(&bytes, &p)
    }

    /// Parses and validates `.npz` bytes; `path` names the source in errors.
    pub fn from_npz_bytes(bytes: &[u8], path: &str) -> Result<Dataset, DatasetError> {
        let arrays = read_npz(bytes).map_err(|source| DatasetError::Npz { path: path.into(), source })?;
        let key_err = |key: &str, message: String| DatasetError::Key { path: path.into(), key: key.into(), message };
        let get = |key: &str| arrays.iter().find(|(k, _)| k == key).map(|(_, a)| a);
        let f32_2d = |key: &str, cols: Option<usize>| -> Result<Option<(usize, usize, Vec<f32>)>, DatasetError> {
            let Some(a) = get(key) else { return Ok(None) };
            let NpyData::F32(v) = &a.data else {
                return Err(key_err(key, format!("expected float32 (<f4), found {}", a.data.dtype())));
            };
            if a.shape.len() != 2 {
                return Err(key_err(key, format!("expected 2 dimensions [N, d], found shape {:?}", a.shape)));
            }
            if let Some(c) = cols {
                if a.shape[1] != c {
                    return Err(key_err(key, format!("expected {c} columns, found shape {:?}", a.shape)));
                }
            }
            if let Some(bad) = v.iter().position(|x| !x.is_finite()) {
                return Err(key_err(
                    key,
                    format!("{} at row {}, column {}", v[bad], bad / a.shape[1].max(1), bad % a.shape[1].max(1)),
                ));
            }
            Ok(Some((a.shape[0], a.shape[1], v.clone())))
        };
        let missing = |key: &str| key_err(key, "missing".into());
        let (n, obs_dim, observations) = f32_2d("observations", None)?.ok_or_else(|| missing("observations"))?;
        let (na, act_dim, actions) = f32_2d("actions", None)?.ok_or_else(|| missing("actions"))?;
        let (ng, _, goals) = f32_2d("goals", Some(2))?.ok_or_else(|| missing("goals"))?;
        let qpos = f32_2d("qpos", Some(15))?;
        let qvel = f32_2d("qvel", Some(14))?;
        let terminals = {
            let a = get("terminals").ok_or_else(|| missing("terminals"))?;
            let NpyData::F32(v) = &a.data else {
                return Err(key_err("terminals", format!("expected float32 (<f4), found {}", a.data.dtype())));
            };
            if a.shape.len() != 1 {
                return Err(key_err("terminals", format!("expected 1 dimension [N], found shape {:?}", a.shape)));
            }
            if let Some(bad) = v.iter().position(|&x| x != 0.0 && x != 1.0) {
                return Err(key_err("terminals", format!("value {} at row {bad}: terminals are 0 or 1", v[bad])));
            }
            v.clone()
        };
        for (key, rows) in [("actions", na), ("goals", ng), ("terminals", terminals.len())] {
            if rows != n {
                return Err(key_err(key, format!("{rows} rows, but `observations` has {n}")));
            }
        }
        for (key, q) in [("qpos", &qpos), ("qvel", &qvel)] {
            if let Some((rows, _, _)) = q {
                if *rows != n {
                    return Err(key_err(key, format!("{rows} rows, but `observations` has {n}")));
                }
            }
        }
        if qpos.is_some() != qvel.is_some() {
            return Err(key_err(
                if qpos.is_some() { "qvel" } else { "qpos" },
                "missing (qpos and qvel come together)".into(),
            ));
        }
        if n == 0 {
            return Err(key_err("observations", "no rows".into()));
        }
        if terminals[n - 1] != 1.0 {
            return Err(key_err(
                "terminals",
                format!("the last row ({}) is not terminal: the last episode is cut short", n - 1),
            ));
        }
        let metadata = match get("metadata") {
            None => serde_json::Value::Null,
            Some(a) => match &a.data {
                NpyData::Str { values, .. } if values.len() == 1 => {
                    serde_json::from_str(&values[0]).map_err(|e| key_err("metadata", format!("not JSON: {e}")))?
                }
                other => {
                    return Err(key_err(
                        "metadata",
                        format!("expected one unicode string, found {} of shape {:?}", other.dtype(), a.shape),
                    ))
                }
            },
        };
        Ok(Dataset {
            obs_dim,
            act_dim,
            observations,
            actions,
            terminals,
            goals,
            qpos: qpos.map(|q| q.2),
            qvel: qvel.map(|q| q.2),
            metadata,
        })
    }
}
