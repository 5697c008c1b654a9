//! The landmark policy's relabelling in QPHIL: IQL on (s_t, a_t, s_t+1) with the goal the
//! first later landmark that differs from s_t's, given as its centroid or as the gateway
//! into it from s_t's landmark ([`LandmarkGoal`]); reward -1 per step, the episode of that
//! goal ending (mask 0) when s_t+1 is inside it.

use qphil_data::dataset::Dataset;
use qphil_data::relabel::GoalBatch;
use qphil_data::rng::Rng;

use crate::landmarks::{LandmarkGoal, Landmarks};
use crate::sequences::landmark_targets;

/// The landmark policy's relabelled transitions.
pub struct LandmarkSampler {
    /// The rows with a next row in their episode and a later landmark that has a centroid
    /// (a landmark the tokenizer's own data never fell in has none: data of another source,
    /// such as fine-tuning's online episodes, can reach one).
    pub rows: Vec<usize>,
    /// Each row's target: the first later landmark that differs from its own.
    pub targets: Vec<u32>,
    /// Whether the row's next state is inside its target (the episode of the goal ends).
    pub reached: Vec<bool>,
    /// Each row's goal: the position standing for its target ([`Landmarks::goal`]).
    pub goals: Vec<[f32; 2]>,
}

impl LandmarkSampler {
    pub fn new(dataset: &Dataset, tokens: &[u32], landmarks: &Landmarks, kind: LandmarkGoal) -> LandmarkSampler {
        let (mut rows, mut targets, mut reached, mut goals) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for r in dataset.episodes() {
            let tg = landmark_targets(&tokens[r.clone()]);
            for (k, t) in r.clone().enumerate() {
                let Some(w) = tg[k] else { continue };
                if let (Some(g), true) = (landmarks.goal(kind, tokens[t], w), t + 1 < r.end) {
                    rows.push(t);
                    targets.push(w);
                    reached.push(tokens[t + 1] == w);
                    goals.push([g[0] as f32, g[1] as f32]);
                }
            }
        }
        LandmarkSampler { rows, targets, reached, goals }
    }

    /// Fills `b` with `n` rows drawn uniformly: goal the target's position, reward -1.
    pub fn fill(&self, dataset: &Dataset, n: usize, rng: &mut Rng, b: &mut GoalBatch) {
        b.clear();
        for _ in 0..n {
            let i = rng.below(self.rows.len());
            b.push_transition(dataset, self.rows[i]);
            b.goals.extend_from_slice(&self.goals[i]);
            b.rewards.push(-1.0);
            b.masks.push(if self.reached[i] { 0.0 } else { 1.0 });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::landmarks::{dataset_tokens, LandmarkMap, TrainedTokenizer};
    use crate::quantizer::{GridTokenizer, Tokenizer};

    /// Two hand-made episodes on a line: x = 0..5 and x = 5..0, actions = +1 / -1.
    fn line_dataset() -> Dataset {
        let xs: Vec<f32> = (0..6).map(|x| x as f32).chain((0..6).rev().map(|x| x as f32)).collect();
        let mut terminals = vec![0.0; 12];
        terminals[5] = 1.0;
        terminals[11] = 1.0;
        Dataset {
            obs_dim: 2,
            act_dim: 1,
            observations: xs.iter().flat_map(|&x| [x, 0.0]).collect(),
            actions: (0..12).map(|i| if i < 6 { 1.0 } else { -1.0 }).collect(),
            terminals,
            goals: vec![0.0; 24],
            qpos: None,
            qvel: None,
            metadata: serde_json::json!({}),
        }
    }

    #[test]
    fn landmark_relabelling_targets_the_next_landmark() {
        let d = line_dataset();
        // Three cells over x in [0, 5]: tokens 0 0 1 1 2 2 and 2 2 1 1 0 0.
        let grid = GridTokenizer { min: [0.0, -1.0], max: [5.0, 1.0], nx: 3, ny: 1 };
        let tokens = dataset_tokens(&d, &grid);
        assert_eq!(tokens, vec![0, 0, 1, 1, 2, 2, 2, 2, 1, 1, 0, 0]);
        let landmarks =
            Landmarks { map: LandmarkMap::new(&d, &tokens, grid.tokens()), tokenizer: TrainedTokenizer::Grid(grid) };
        let s = LandmarkSampler::new(&d, &tokens, &landmarks, LandmarkGoal::Centroid);
        // Rows with a later landmark and a next row in the episode.
        assert_eq!(s.rows, vec![0, 1, 2, 3, 6, 7, 8, 9]);
        assert_eq!(s.targets, vec![1, 1, 2, 2, 1, 1, 0, 0]);
        // The episode of the goal ends when the next state is inside the target landmark.
        assert_eq!(s.reached, vec![false, true, false, true, false, true, false, true]);
        let mut b = GoalBatch::default();
        s.fill(&d, 64, &mut Rng::new(0), &mut b);
        for i in 0..64 {
            let x = b.obs[2 * i];
            let row = s.rows.iter().position(|&r| d.observation(r)[0] == x && d.actions[r] == b.actions[i]).unwrap();
            assert_eq!(
                b.goals[2 * i],
                landmarks.map.centroids[s.targets[row] as usize][0] as f32,
                "goal = the target landmark's centroid"
            );
            assert_eq!(b.masks[i], if s.reached[row] { 0.0 } else { 1.0 });
            assert_eq!(b.rewards[i], -1.0);
            assert_eq!(b.next_obs[2 * i], x + b.actions[i], "the next state follows the action");
        }
        // Landmark 1's centroid is the mean of x = 2, 3, 3, 2.
        assert_eq!(landmarks.map.centroids[1], [2.5, 0.0]);
        assert!(landmarks.map.adjacent(0, 1) && landmarks.map.adjacent(1, 2) && !landmarks.map.adjacent(0, 2));
    }

    #[test]
    fn gateway_goals_are_where_the_data_enters_the_target_from_the_row_s_landmark() {
        let d = line_dataset();
        let grid = GridTokenizer { min: [0.0, -1.0], max: [5.0, 1.0], nx: 3, ny: 1 };
        let tokens = dataset_tokens(&d, &grid);
        let map = LandmarkMap::new(&d, &tokens, grid.tokens());
        // Steps 0 -> 1 enter at x = 2, 1 -> 2 at 4, 2 -> 1 at 3, 1 -> 0 at 1.
        let want = [((0, 1), 2.0), ((1, 2), 4.0), ((2, 1), 3.0), ((1, 0), 1.0)];
        assert_eq!(map.gateways.len(), 4);
        for (e, x) in want {
            assert_eq!(map.gateways[&e], [x, 0.0], "{e:?}");
        }
        let landmarks = Landmarks { map, tokenizer: TrainedTokenizer::Grid(grid) };
        let s = LandmarkSampler::new(&d, &tokens, &landmarks, LandmarkGoal::Gateway);
        let c = LandmarkSampler::new(&d, &tokens, &landmarks, LandmarkGoal::Centroid);
        assert_eq!((&s.rows, &s.targets, &s.reached), (&c.rows, &c.targets, &c.reached), "only the goals differ");
        // Landmark 1 is entered at x = 2 going right and at x = 3 going left; its centroid is 2.5.
        let xs: Vec<f32> = s.goals.iter().map(|g| g[0]).collect();
        assert_eq!(xs, vec![2.0, 2.0, 4.0, 4.0, 3.0, 3.0, 1.0, 1.0]);
        assert!(c.goals.iter().zip(&c.targets).all(|(g, &t)| g[0] as f64 == landmarks.map.centroids[t as usize][0]));
        // The checkpoint keeps the gateways; one written before they were kept reads back
        // without, and gateway goals then fall back to the centroid.
        let back = Landmarks::from_bytes(&landmarks.to_bytes()).unwrap();
        assert_eq!(back.map, landmarks.map);
        let mut old = landmarks.clone();
        old.map.gateways.clear();
        let old = Landmarks::from_bytes(&old.to_bytes()).unwrap();
        assert!(!old.map.has_gateways() && back.map.has_gateways());
        assert_eq!(old.goal(LandmarkGoal::Gateway, 0, 1), Some([2.5, 0.0]));
        assert_eq!(back.goal(LandmarkGoal::Gateway, 0, 1), Some([2.0, 0.0]));
        assert_eq!(back.goal(LandmarkGoal::Gateway, 0, 2), Some([4.5, 0.0]), "no step 0 -> 2: the centroid");
    }

    #[test]
    fn a_target_landmark_without_data_is_not_a_goal() {
        let d = line_dataset();
        let grid = GridTokenizer { min: [0.0, -1.0], max: [5.0, 1.0], nx: 3, ny: 1 };
        // The landmark map of x = 0, 1, 2 alone: landmark 2 has no centroid.
        let mut first = d.clone();
        first.observations.truncate(6);
        first.actions.truncate(3);
        first.goals.truncate(6);
        first.terminals = vec![0.0, 0.0, 1.0];
        let map = LandmarkMap::new(&first, &dataset_tokens(&first, &grid), grid.tokens());
        let landmarks = Landmarks { map, tokenizer: TrainedTokenizer::Grid(grid.clone()) };
        assert!(landmarks.centroid(2).is_none());
        let s = LandmarkSampler::new(&d, &dataset_tokens(&d, &grid), &landmarks, LandmarkGoal::Centroid);
        assert_eq!(s.rows, vec![0, 1, 6, 7, 8, 9], "rows 2 and 3, toward landmark 2, are left out");
        let mut b = GoalBatch::default();
        s.fill(&d, 32, &mut Rng::new(1), &mut b);
        assert!(b.goals.iter().all(|g| g.is_finite()));
    }
}
