//! Landmarks on a dataset: the token of every row, each episode's collapsed landmark
//! sequence, the landmark map (each landmark's centroid and row count, the graph of the
//! landmarks the data steps between with each step's gateway), the position the landmark
//! policy is given for a target landmark ([`LandmarkGoal`]), and `tokenizer.safetensors`
//! (the trained tokenizer with its map).

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use qphil_data::dataset::Dataset;

use crate::nn::checkpoint::{self, CheckpointError, Tensor};
use crate::quantizer::{GridTokenizer, Tokenizer, VqTokenizer};

/// The token of every row of `dataset` (its position: the first two observation entries).
pub fn dataset_tokens(dataset: &Dataset, tokenizer: &dyn Tokenizer) -> Vec<u32> {
    let xy: Vec<[f64; 2]> = dataset.positions().collect();
    let mut out = vec![0; xy.len()];
    for (c, o) in xy.chunks(4096).zip(out.chunks_mut(4096)) {
        tokenizer.tokens_of(c, o);
    }
    out
}

/// Each episode of `dataset` as its collapsed landmark sequence.
pub fn dataset_sequences(dataset: &Dataset, tokenizer: &dyn Tokenizer) -> Vec<Vec<u32>> {
    let tokens = dataset_tokens(dataset, tokenizer);
    dataset.episodes().into_iter().map(|range| crate::sequences::collapse(&tokens[range])).collect()
}

/// What a tokenizer's landmarks look like on a dataset: each token's centroid (the mean
/// position of the rows in it) and row count, the landmark graph (an edge a -> b where a
/// trajectory steps from a to b) and each edge's gateway (the mean position of the first
/// rows in b after such a step: where the data enters b from a).
#[derive(Clone, Debug, PartialEq)]
pub struct LandmarkMap {
    pub centroids: Vec<[f64; 2]>,
    pub counts: Vec<usize>,
    pub edges: BTreeSet<(u32, u32)>,
    /// One per edge; empty in a `tokenizer.safetensors` written before gateways were kept.
    pub gateways: BTreeMap<(u32, u32), [f64; 2]>,
}

/// The position the landmark policy is given as the goal for its target landmark, in
/// training and at run time alike.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum LandmarkGoal {
    /// The target's centroid (qphil's first choice; the paper leaves it open).
    #[default]
    Centroid,
    /// The gateway from the agent's landmark into the target (the target's centroid where
    /// the data never stepped between the two). An ablation: on the ant it reached 10.6%
    /// on antmaze-large against the centroid's 91.1% (RESULTS.md).
    Gateway,
}

impl LandmarkMap {
    pub fn new(dataset: &Dataset, tokens: &[u32], vocab: usize) -> LandmarkMap {
        let mut sums = vec![[0.0f64; 2]; vocab];
        let mut counts = vec![0usize; vocab];
        for (p, &t) in dataset.positions().zip(tokens) {
            sums[t as usize][0] += p[0];
            sums[t as usize][1] += p[1];
            counts[t as usize] += 1;
        }
        // Rounded to f32, as the checkpoint stores them, so a loaded map equals this one.
        let centroids =
            sums.iter()
                .zip(&counts)
                .map(|(s, &c)| {
                    if c > 0 {
                        [(s[0] / c as f64) as f32 as f64, (s[1] / c as f64) as f32 as f64]
                    } else {
                        [f64::NAN; 2]
                    }
                })
                .collect();
        let mut entries: BTreeMap<(u32, u32), ([f64; 2], usize)> = BTreeMap::new();
        let xy: Vec<[f64; 2]> = dataset.positions().collect();
        for range in dataset.episodes() {
            for t in range.start..range.end.saturating_sub(1) {
                let (a, b) = (tokens[t], tokens[t + 1]);
                if a != b {
                    let e = entries.entry((a, b)).or_insert(([0.0; 2], 0));
                    e.0[0] += xy[t + 1][0];
                    e.0[1] += xy[t + 1][1];
                    e.1 += 1;
                }
            }
        }
        let edges = entries.keys().copied().collect();
        // Rounded to f32 like the centroids.
        let gateways = entries
            .into_iter()
            .map(|(e, (s, n))| (e, [(s[0] / n as f64) as f32 as f64, (s[1] / n as f64) as f32 as f64]))
            .collect();
        LandmarkMap { centroids, counts, edges, gateways }
    }

    /// Whether this map has its edges' gateways (maps read from checkpoints written before
    /// gateways were kept do not).
    pub fn has_gateways(&self) -> bool {
        self.gateways.len() == self.edges.len()
    }

    /// Tokens with at least one dataset row.
    pub fn used(&self) -> usize {
        self.counts.iter().filter(|&&c| c > 0).count()
    }

    /// Whether the data steps directly between landmarks a and b (either way).
    pub fn adjacent(&self, a: u32, b: u32) -> bool {
        self.edges.contains(&(a, b)) || self.edges.contains(&(b, a))
    }

    /// A plan is valid when each consecutive pair of its landmarks is adjacent.
    pub fn plan_is_valid(&self, plan: &[u32]) -> bool {
        plan.windows(2).all(|w| self.adjacent(w[0], w[1]))
    }
}

/// The tokenizer a QPHIL agent was trained with.
// The grid is four numbers beside the VQ-VAE; one tokenizer per run, so no box.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
pub enum TrainedTokenizer {
    Vq(VqTokenizer),
    Grid(GridTokenizer),
}

impl Tokenizer for TrainedTokenizer {
    fn tokens(&self) -> usize {
        match self {
            TrainedTokenizer::Vq(t) => t.tokens(),
            TrainedTokenizer::Grid(t) => t.tokens(),
        }
    }
    fn tokens_of(&self, xy: &[[f64; 2]], out: &mut [u32]) {
        match self {
            TrainedTokenizer::Vq(t) => t.tokens_of(xy, out),
            TrainedTokenizer::Grid(t) => t.tokens_of(xy, out),
        }
    }
}

/// A tokenizer with its landmark map: the contents of `tokenizer.safetensors`.
#[derive(Clone, Debug)]
pub struct Landmarks {
    pub tokenizer: TrainedTokenizer,
    pub map: LandmarkMap,
}

impl Landmarks {
    /// The centroid of landmark `t` (the position fed to the landmark policy); a token no
    /// dataset row fell in has none.
    pub fn centroid(&self, t: u32) -> Option<[f64; 2]> {
        self.map.centroids.get(t as usize).copied().filter(|c| c[0].is_finite())
    }

    /// The landmark policy's goal for an agent in landmark `from` targeting landmark `to`;
    /// none when `to` has no centroid (no data fell in it).
    pub fn goal(&self, kind: LandmarkGoal, from: u32, to: u32) -> Option<[f64; 2]> {
        let centroid = self.centroid(to)?;
        Some(match kind {
            LandmarkGoal::Centroid => centroid,
            LandmarkGoal::Gateway => self.map.gateways.get(&(from, to)).copied().unwrap_or(centroid),
        })
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let k = self.map.centroids.len();
        let (mut tensors, tok_meta) = match &self.tokenizer {
            TrainedTokenizer::Vq(v) => (v.tensors(), v.meta()),
            TrainedTokenizer::Grid(g) => {
                (Vec::new(), serde_json::json!({"kind": "grid", "min": g.min, "max": g.max, "nx": g.nx, "ny": g.ny}))
            }
        };
        tensors.push(Tensor {
            name: "landmarks.centroids".into(),
            shape: vec![k, 2],
            data: self.map.centroids.iter().flat_map(|c| [c[0] as f32, c[1] as f32]).collect(),
        });
        tensors.push(Tensor {
            name: "landmarks.counts".into(),
            shape: vec![k],
            data: self.map.counts.iter().map(|&c| c as f32).collect(),
        });
        if self.map.has_gateways() && !self.map.edges.is_empty() {
            tensors.push(Tensor {
                name: "landmarks.gateways".into(),
                shape: vec![self.map.edges.len(), 2],
                data: self.map.edges.iter().flat_map(|e| self.map.gateways[e].map(|v| v as f32)).collect(),
            });
        }
        let edges: Vec<[u32; 2]> = self.map.edges.iter().map(|&(a, b)| [a, b]).collect();
        checkpoint::to_bytes(&tensors, &serde_json::json!({"kind": "landmarks", "tokenizer": tok_meta, "edges": edges}))
    }

    /// Reads `tokenizer.safetensors`, checking every tensor.
    pub fn from_bytes(bytes: &[u8]) -> Result<Landmarks, CheckpointError> {
        let (tensors, meta) = checkpoint::from_bytes(bytes)?;
        let bad = |m: String| CheckpointError::Config(m);
        if meta.get("kind").and_then(|k| k.as_str()) != Some("landmarks") {
            return Err(bad("not a tokenizer checkpoint (metadata kind is not \"landmarks\")".into()));
        }
        let tm = &meta["tokenizer"];
        let (tokenizer_tensors, landmark_tensors): (Vec<Tensor>, Vec<Tensor>) =
            tensors.into_iter().partition(|t| t.name.starts_with("tokenizer."));
        let tokenizer = match tm.get("kind").and_then(|k| k.as_str()) {
            Some("vq") => TrainedTokenizer::Vq(VqTokenizer::from_parts(tokenizer_tensors, tm)?),
            Some("grid") => {
                checkpoint::expect_tensors(tokenizer_tensors, &[])?;
                let g: Result<GridTokenizer, String> = (|| {
                    let pair =
                        |k: &str| serde_json::from_value::<[f64; 2]>(tm[k].clone()).map_err(|e| format!("{k}: {e}"));
                    let n = |k: &str| {
                        tm[k]
                            .as_u64()
                            .filter(|&v| v > 0)
                            .map(|v| v as usize)
                            .ok_or(format!("{k}: not a positive count"))
                    };
                    Ok(GridTokenizer { min: pair("min")?, max: pair("max")?, nx: n("nx")?, ny: n("ny")? })
                })();
                TrainedTokenizer::Grid(g.map_err(|e| bad(format!("grid tokenizer: {e}")))?)
            }
            other => return Err(bad(format!("unknown tokenizer kind {other:?}"))),
        };
        let k = tokenizer.tokens();
        let (gateway_tensor, landmark_tensors): (Vec<Tensor>, Vec<Tensor>) =
            landmark_tensors.into_iter().partition(|t| t.name == "landmarks.gateways");
        let mut lm = checkpoint::expect_tensors(
            landmark_tensors,
            &[("landmarks.centroids".into(), vec![k, 2]), ("landmarks.counts".into(), vec![k])],
        )?;
        let (c, n) = (lm.remove("landmarks.centroids").unwrap(), lm.remove("landmarks.counts").unwrap());
        let edges: Vec<[u32; 2]> =
            serde_json::from_value(meta["edges"].clone()).map_err(|e| bad(format!("edges: {e}")))?;
        if let Some(e) = edges.iter().find(|e| e[0] as usize >= k || e[1] as usize >= k) {
            return Err(bad(format!("edge {e:?} names a token beyond {k}")));
        }
        let edges: BTreeSet<(u32, u32)> = edges.iter().map(|e| (e[0], e[1])).collect();
        let gateways = match gateway_tensor.into_iter().next() {
            None => BTreeMap::new(),
            Some(g) if g.shape != [edges.len(), 2] => {
                return Err(CheckpointError::Tensor {
                    name: g.name,
                    message: format!("shape {:?}, the {} edges need [{}, 2]", g.shape, edges.len(), edges.len()),
                })
            }
            Some(g) => edges.iter().copied().zip(g.data.chunks_exact(2).map(|p| [p[0] as f64, p[1] as f64])).collect(),
        };
        let map = LandmarkMap {
            centroids: c.data.chunks_exact(2).map(|p| [p[0] as f64, p[1] as f64]).collect(),
            counts: n.data.iter().map(|&v| v as usize).collect(),
            edges,
            gateways,
        };
        Ok(Landmarks { tokenizer, map })
    }
}
