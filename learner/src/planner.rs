//! QPHIL's planner: a GPT over landmark tokens that writes the landmarks from a start to a
//! goal, trained by teacher forcing on the dataset's (optionally stitched) landmark
//! sequences.
//!
//! Vocabulary, for a tokenizer of K tokens: `0..K` are landmarks in a plan, `K..2K` the goal
//! landmark (token K + g, always the first position), `2K` padding. A training example is a
//! piece of a sequence, `s[i..=j]`, with goal g = s[j] cut at the first time the piece
//! reaches g and its loops cut (see below: a trajectory hovering on the border of two
//! landmarks writes `a b a b ...`, which would teach the planner to loop); its input is `[K + g, s[i], ..., s[j - 1]]` and position p predicts `s[i + p]`
//! (the first position, the goal, predicts nothing). Generation feeds the goal and the start
//! landmark and then its own choices (greedy by default, or sampled with a temperature)
//! until it writes the goal or the plan reaches the context length; loops are then cut
//! (a landmark met twice keeps only its last visit), so a plan never revisits a landmark.

use qphil_data::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::nn::adam::{Adam, AdamConfig};
use crate::nn::checkpoint::{self, CheckpointError};
use crate::nn::gpt::{Gpt, GptCache, GptConfig};
use crate::nn::Params;

/// The planner's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    pub layers: usize,
    pub dim: usize,
    pub heads: usize,
    /// Positions: the goal plus at most `context - 1` plan landmarks.
    pub context: usize,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// 0: greedy decoding; above 0: sampling at this temperature.
    pub temperature: f64,
    /// Global gradient-norm clip of the optimiser.
    #[serde(skip_serializing_if = "clip_norm_is_default")]
    pub clip_norm: f64,
}

fn clip_norm_is_default(v: &f64) -> bool {
    crate::config::hide(*v == 1.0)
}

impl Default for PlannerConfig {
    /// The component's own defaults: what a checkpoint's settings lacking a newer knob are
    /// read with, and the base of tests. An agent's run defaults are in its file
    /// (`agents/*.rs`: QPHIL's in `QphilConfig::default`).
    fn default() -> Self {
        PlannerConfig {
            layers: 2,
            dim: 64,
            heads: 4,
            context: 32,
            steps: 2000,
            batch: 64,
            lr: 1e-3,
            weight_decay: 0.01,
            temperature: 0.0,
            clip_norm: 1.0,
        }
    }
}

/// A generated plan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Landmarks from the start's to the goal's (loops cut).
    pub landmarks: Vec<u32>,
    /// Whether the planner wrote the goal within its context (otherwise the plan ends
    /// where it stopped).
    pub reaches_goal: bool,
}

/// Progress of [`Planner::train`].
#[derive(Clone, Copy, Debug)]
pub struct PlannerProgress {
    pub step: usize,
    pub loss: f64,
    /// Next-token accuracy of the batch (argmax against the data's next landmark).
    pub accuracy: f64,
}

/// A landmark planner.
#[derive(Clone, Debug)]
pub struct Planner {
    pub config: PlannerConfig,
    /// Landmark tokens K.
    pub landmarks: usize,
    pub gpt: Gpt,
    pub params: Params<f32>,
}

/// What one training run of [`Planner::train_mixed`] draws from and for how long.
#[derive(Clone, Copy, Debug)]
pub struct PlannerTraining<'a> {
    /// A second set of sequences, each example drawn from it with probability `extra_share`.
    pub extra: &'a [Vec<u32>],
    pub extra_share: f64,
    /// Training steps and AdamW's learning rate.
    pub steps: usize,
    pub lr: f64,
}

impl Planner {
    pub fn new(config: &PlannerConfig, landmarks: usize, seed: u64) -> Result<Planner, String> {
        if config.context < 3 || config.dim == 0 || config.heads == 0 || !config.dim.is_multiple_of(config.heads) {
            return Err(format!(
                "planner: context {} must be at least 3 and dim {} a positive multiple of heads {}",
                config.context, config.dim, config.heads
            ));
        }
        let mut params = Params::<f32>::new();
        let gpt = Gpt::new(
            &mut params,
            GptConfig {
                vocab: 2 * landmarks + 1,
                context: config.context,
                dim: config.dim,
                heads: config.heads,
                layers: config.layers,
            },
            &mut Rng::new(seed),
        );
        Ok(Planner { config: config.clone(), landmarks, gpt, params })
    }

    fn pad(&self) -> usize {
        2 * self.landmarks
    }

    /// Trains on `sequences` (collapsed landmark sequences; those shorter than 2 are
    /// skipped) for `config.steps` steps at `config.lr` with a fresh optimiser.
    /// Deterministic by `seed`.
    pub fn train(
        &mut self,
        sequences: &[Vec<u32>],
        seed: u64,
        report_every: usize,
        progress: impl FnMut(&PlannerProgress),
    ) -> Result<(), String> {
        let how = PlannerTraining { extra: &[], extra_share: 0.0, steps: self.config.steps, lr: self.config.lr };
        self.train_mixed(sequences, &how, seed, report_every, progress)
    }

    /// [`Planner::train`] for `how.steps` steps at `how.lr` (the config, which the saved
    /// planner records, is left as it is), on two sets of sequences: each example of a
    /// batch comes from `how.extra` with probability `how.extra_share` (when it has a usable
    /// sequence), else from `sequences`. With no usable `extra` the draws, and so the
    /// weights, are those of [`Planner::train`] on `sequences` alone. Fine-tuning uses it to
    /// mix the agent's successful online episodes into the offline sequences.
    pub fn train_mixed(
        &mut self,
        sequences: &[Vec<u32>],
        how: &PlannerTraining,
        seed: u64,
        report_every: usize,
        mut progress: impl FnMut(&PlannerProgress),
    ) -> Result<(), String> {
        let PlannerTraining { extra, extra_share, steps, lr } = *how;
        let usable: Vec<&Vec<u32>> = sequences.iter().filter(|s| s.len() >= 2).collect();
        let extra: Vec<&Vec<u32>> = extra.iter().filter(|s| s.len() >= 2).collect();
        if usable.is_empty() {
            return Err("planner: no landmark sequence has two landmarks".into());
        }
        if let Some(t) = usable.iter().chain(&extra).flat_map(|s| s.iter()).find(|&&t| t as usize >= self.landmarks) {
            return Err(format!("planner: token {t} out of range ({} landmarks)", self.landmarks));
        }
        let mixed = !extra.is_empty() && extra_share > 0.0;
        let (c, b, k) = (self.config.context, self.config.batch, self.landmarks);
        let vocab = 2 * k + 1;
        let mut rng = Rng::new(seed);
        let mut opt = Adam::new(
            AdamConfig {
                lr,
                weight_decay: self.config.weight_decay,
                clip_norm: Some(self.config.clip_norm),
                ..Default::default()
            },
            &self.params,
        );
        let mut tokens = vec![0usize; b * c];
        let mut targets: Vec<Option<usize>> = vec![None; b * c];
        let mut cache = GptCache::default();
        let mut dlogits = vec![0.0f32; vocab * b * c];
        let (mut loss_sum, mut acc_sum, mut seen) = (0.0, 0.0, 0usize);
        for step in 0..steps {
            for row in 0..b {
                let s = if mixed && rng.next_f64() < extra_share {
                    extra[rng.below(extra.len())]
                } else {
                    usable[rng.below(usable.len())]
                };
                let i = rng.below(s.len() - 1);
                let far = (s.len() - 1).min(i + c - 1);
                let j0 = i + 1 + rng.below(far - i);
                let g = s[j0];
                let j = (i + 1..=j0).find(|&j| s[j] == g).unwrap();
                let piece = cut_loops(&s[i..=j]);
                let (tk, tg) = (&mut tokens[row * c..(row + 1) * c], &mut targets[row * c..(row + 1) * c]);
                tk.iter_mut().for_each(|t| *t = 2 * k);
                tg.iter_mut().for_each(|t| *t = None);
                tk[0] = k + g as usize;
                for p in 1..piece.len() {
                    tk[p] = piece[p - 1] as usize;
                    tg[p] = Some(piece[p] as usize);
                }
            }
            self.params.zero_grad();
            let logits = self.gpt.forward(&self.params.values, &tokens, b, c, &mut cache);
            let (loss, acc) = crate::nn::loss::masked_cross_entropy(logits, vocab, &targets, &mut dlogits);
            let Params { values, grads } = &mut self.params;
            self.gpt.backward(values, grads, &tokens, b, c, &mut cache, &dlogits);
            opt.step(&mut self.params);
            loss_sum += loss;
            acc_sum += acc;
            seen += 1;
            if report_every > 0 && ((step + 1) % report_every == 0 || step + 1 == steps) {
                progress(&PlannerProgress {
                    step: step + 1,
                    loss: loss_sum / seen as f64,
                    accuracy: acc_sum / seen as f64,
                });
                (loss_sum, acc_sum, seen) = (0.0, 0.0, 0);
            }
        }
        Ok(())
    }

    /// Plans from each start landmark to its goal landmark, all in one batch through the
    /// key/value cache. `rngs` holds one random stream per plan, used only when sampling
    /// (temperature above 0), so a plan does not depend on the others in its batch.
    pub fn plan_batch(&self, starts: &[u32], goals: &[u32], rngs: &mut [Rng]) -> Vec<Plan> {
        self.plan_batch_within(starts, goals, None, self.config.temperature, rngs)
    }

    /// [`Planner::plan_batch`] at `temperature` (0: greedy), with each next landmark chosen
    /// only among those `allowed` after the current one when given (graph-constrained
    /// decoding; a landmark with no allowed successor falls back to the unconstrained choice).
    pub fn plan_batch_within(
        &self,
        starts: &[u32],
        goals: &[u32],
        allowed: Option<&dyn Fn(u32, u32) -> bool>,
        temperature: f64,
        rngs: &mut [Rng],
    ) -> Vec<Plan> {
        assert_eq!(starts.len(), goals.len(), "one goal per start");
        assert_eq!(starts.len(), rngs.len(), "one random stream per start");
        let n = starts.len();
        let k = self.landmarks;
        let mut plans: Vec<Vec<u32>> = starts.iter().map(|&s| vec![s]).collect();
        let mut done: Vec<bool> = starts.iter().zip(goals).map(|(s, g)| s == g).collect();
        if n == 0 {
            return Vec::new();
        }
        let mut dec = self.gpt.decoder::<f32>(n);
        let feed: Vec<usize> = goals.iter().map(|&g| k + g as usize).collect();
        self.gpt.step(&self.params.values, &feed, &mut dec);
        let mut feed: Vec<usize> = starts.iter().map(|&s| s as usize).collect();
        for _ in 1..self.config.context {
            if done.iter().all(|&d| d) {
                break;
            }
            let logits = self.gpt.step(&self.params.values, &feed, &mut dec);
            for b in 0..n {
                if done[b] {
                    feed[b] = self.pad();
                    continue;
                }
                let col = &logits[b * (2 * k + 1)..b * (2 * k + 1) + k];
                let last = *plans[b].last().unwrap();
                let next = match allowed {
                    Some(ok) if (0..k as u32).any(|t| ok(last, t)) => {
                        let masked: Vec<f32> = col
                            .iter()
                            .enumerate()
                            .map(|(t, &v)| if ok(last, t as u32) { v } else { f32::NEG_INFINITY })
                            .collect();
                        choose(&masked, temperature, &mut rngs[b]) as u32
                    }
                    _ => choose(col, temperature, &mut rngs[b]) as u32,
                };
                plans[b].push(next);
                feed[b] = next as usize;
                if next == goals[b] || plans[b].len() >= self.config.context - 1 {
                    done[b] = true;
                }
            }
        }
        plans
            .into_iter()
            .zip(goals)
            .map(|(p, &g)| {
                let reaches_goal = p.last() == Some(&g);
                Plan { landmarks: cut_loops(&p), reaches_goal }
            })
            .collect()
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        checkpoint::to_bytes(
            &self.gpt.tensors(&self.params.values, "planner"),
            &serde_json::json!({"kind": "planner", "planner": serde_json::to_value(&self.config).unwrap(), "landmarks": self.landmarks}),
        )
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Planner, CheckpointError> {
        let (tensors, meta) = checkpoint::from_bytes(bytes)?;
        let bad = |m: String| CheckpointError::Config(m);
        if meta.get("kind").and_then(|k| k.as_str()) != Some("planner") {
            return Err(bad("not a planner checkpoint (metadata kind is not \"planner\")".into()));
        }
        let config: PlannerConfig =
            serde_json::from_value(meta["planner"].clone()).map_err(|e| bad(format!("planner settings: {e}")))?;
        let landmarks = meta["landmarks"].as_u64().ok_or_else(|| bad("no landmark count".into()))? as usize;
        let mut p = Planner::new(&config, landmarks, 0).map_err(bad)?;
        let map = checkpoint::expect_tensors(tensors, &p.gpt.tensor_shapes("planner"))?;
        p.gpt.load_tensors(&mut p.params.values, &map, "planner");
        Ok(p)
    }
}

/// Greedy (temperature 0) or sampled choice among `logits`.
fn choose(logits: &[f32], temperature: f64, rng: &mut Rng) -> usize {
    let best = logits.iter().enumerate().fold((0, f32::NEG_INFINITY), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
    if temperature <= 0.0 {
        return best.0;
    }
    let w: Vec<f64> = logits.iter().map(|&v| ((v - best.1) as f64 / temperature).exp()).collect();
    let mut u = rng.next_f64() * w.iter().sum::<f64>();
    for (i, &x) in w.iter().enumerate() {
        u -= x;
        if u <= 0.0 {
            return i;
        }
    }
    w.len() - 1
}

/// Removes loops: from each landmark, jumps to its last occurrence.
/// `[1, 2, 3, 2, 4]` -> `[1, 2, 4]`.
pub fn cut_loops(plan: &[u32]) -> Vec<u32> {
    let mut out = Vec::with_capacity(plan.len());
    let mut i = 0;
    while i < plan.len() {
        let last = plan.iter().rposition(|&t| t == plan[i]).unwrap();
        out.push(plan[i]);
        i = last + 1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loops_are_cut() {
        assert_eq!(cut_loops(&[1, 2, 3, 2, 4]), vec![1, 2, 4]);
        assert_eq!(cut_loops(&[1, 2, 1, 3]), vec![1, 3]);
        assert_eq!(cut_loops(&[5]), vec![5]);
        assert_eq!(cut_loops(&[1, 2, 3]), vec![1, 2, 3]);
    }

    /// The planner learns to walk a chain of landmarks 0 - 1 - ... - 7 both ways from
    /// sequences that walk it end to end, and its plans join any two landmarks.
    #[test]
    fn planner_learns_a_chain() {
        let up: Vec<u32> = (0..8).collect();
        let down: Vec<u32> = (0..8).rev().collect();
        let seqs = vec![up, down];
        let cfg =
            PlannerConfig { dim: 32, heads: 2, context: 12, steps: 400, batch: 32, lr: 3e-3, ..Default::default() };
        let mut p = Planner::new(&cfg, 8, 1).unwrap();
        let mut last = None;
        p.train(&seqs, 2, 100, |r| last = Some(*r)).unwrap();
        assert!(last.unwrap().accuracy > 0.95, "{last:?}");
        let starts = [0u32, 7, 2, 5];
        let goals = [7u32, 0, 6, 1];
        let plans = p.plan_batch(&starts, &goals, &mut [Rng::new(0), Rng::new(1), Rng::new(2), Rng::new(3)]);
        for ((pl, &s), &g) in plans.iter().zip(&starts).zip(&goals) {
            assert!(pl.reaches_goal, "{pl:?}");
            let want: Vec<u32> = if s < g { (s..=g).collect() } else { (g..=s).rev().collect() };
            assert_eq!(pl.landmarks, want);
        }
        // A checkpoint plans the same.
        let q = Planner::from_bytes(&p.to_bytes()).unwrap();
        assert_eq!(q.plan_batch(&starts, &goals, &mut [Rng::new(0), Rng::new(1), Rng::new(2), Rng::new(3)]), plans);
        let bytes = p.to_bytes();
        assert!(Planner::from_bytes(&bytes[..bytes.len() - 10]).is_err(), "a truncated checkpoint is refused");
    }

    /// Fine-tuning's mixed training: a planner that only saw the chain walked upwards
    /// learns the downward walk from a second set of sequences, and with no usable second
    /// set it trains to the same bytes as `train`.
    #[test]
    fn mixed_training_learns_the_second_set() {
        let up: Vec<Vec<u32>> = vec![(0..8).collect()];
        let down: Vec<Vec<u32>> = vec![(0..8).rev().collect()];
        // One step count and rate for `train` (the config) and `train_mixed` (`mix`), so the
        // two can give the same bytes.
        const STEPS: usize = 300;
        const LR: f64 = 3e-3;
        let cfg =
            PlannerConfig { dim: 32, heads: 2, context: 12, steps: STEPS, batch: 32, lr: LR, ..Default::default() };
        let mut p = Planner::new(&cfg, 8, 1).unwrap();
        p.train(&up, 2, 0, |_| {}).unwrap();
        let plan = |p: &Planner| p.plan_batch(&[7], &[0], &mut [Rng::new(0)]).remove(0);
        fn mix(extra: &[Vec<u32>], extra_share: f64) -> PlannerTraining<'_> {
            PlannerTraining { extra, extra_share, steps: STEPS, lr: LR }
        }
        assert_ne!(plan(&p).landmarks, (0..8).rev().collect::<Vec<u32>>(), "up only: no downward plan");
        // Nothing usable to mix in (or a share of 0): the bytes of `train`.
        let mut a = p.clone();
        a.train(&up, 3, 0, |_| {}).unwrap();
        for (extra, share) in [(vec![vec![4u32]], 0.5), (down.clone(), 0.0)] {
            let mut b = p.clone();
            b.train_mixed(&up, &mix(&extra, share), 3, 0, |_| {}).unwrap();
            assert_eq!(a.to_bytes(), b.to_bytes());
        }
        // Half of each batch from the downward walk: both ways are planned.
        let mut m = p.clone();
        m.train_mixed(&up, &mix(&down, 0.5), 3, 0, |_| {}).unwrap();
        assert_eq!(plan(&m).landmarks, (0..8).rev().collect::<Vec<u32>>());
        let up_plan = m.plan_batch(&[0], &[7], &mut [Rng::new(0)]).remove(0);
        assert_eq!(up_plan.landmarks, (0..8).collect::<Vec<u32>>());
        // Out-of-range tokens in the second set are refused.
        assert!(m.train_mixed(&up, &mix(&[vec![1, 9]], 0.5), 3, 0, |_| {}).is_err());
    }
}
