//! Goal relabelling of offline transitions, shaped as OGBench's `GCDataset` / `HGCDataset`
//! sample it: each batch row is a transition (s_t, a_t, s_t+1) of the dataset, with a goal
//! drawn from
//!
//! - the state itself (`p_cur`: reward 0 and the episode of the goal ends, mask 0),
//! - a later state of the same trajectory (`p_traj`), a [`Offset`] ahead, clamped to the
//!   trajectory's last row,
//! - any dataset row (`p_random`),
//!
//! with reward `success - 1` and mask `1 - success`, success meaning the goal row is s_t's
//! own. A goal is the first `goal_dim` entries of its row's observation (2: the position;
//! `obs_dim`: the full state, as OGBench's ant goals). Subgoals for a hierarchical actor are
//! the row `subgoal_steps` ahead on the trajectory ([`GoalSampler::subgoal_row`]).
//!
//! The draws per row are: the transition row, then one uniform deciding the source when more
//! than one source has a share, then the offset (geometric or uniform) or the random row.

use crate::dataset::Dataset;
use crate::episodes::Episodes;
use crate::rng::Rng;

/// How far ahead a trajectory goal lies.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Offset {
    /// k >= 1 steps with P(k) = (1 - discount) discount^(k - 1) (OGBench's `geom_sample`).
    Geometric { discount: f64 },
    /// Uniformly 1 to `horizon` steps ahead.
    Within { horizon: usize },
    /// Uniformly any later row of the trajectory (OGBench's actor goals without
    /// `geom_sample`).
    ToEnd,
}

/// Where goals come from: the shares of the three sources (summing to 1) and the offset of
/// trajectory goals.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GoalMix {
    pub p_cur: f64,
    pub p_traj: f64,
    pub p_random: f64,
    pub offset: Offset,
}

impl GoalMix {
    /// HIQL's (and OGBench's) value goals: 20% the state, 50% its trajectory at a geometric
    /// offset, 30% random.
    pub fn value(discount: f64) -> GoalMix {
        GoalMix { p_cur: 0.2, p_traj: 0.5, p_random: 0.3, offset: Offset::Geometric { discount } }
    }

    /// Actor goals any later row of the trajectory, uniformly.
    pub fn actor_to_end() -> GoalMix {
        GoalMix { p_cur: 0.0, p_traj: 1.0, p_random: 0.0, offset: Offset::ToEnd }
    }

    /// Actor goals a uniform 1 to `horizon` steps ahead on the trajectory.
    pub fn actor_within(horizon: usize) -> GoalMix {
        GoalMix { p_cur: 0.0, p_traj: 1.0, p_random: 0.0, offset: Offset::Within { horizon } }
    }

    /// Refuses shares that are negative, not finite or do not sum to 1.
    pub fn check(&self) -> Result<(), String> {
        let p = [self.p_cur, self.p_traj, self.p_random];
        if p.iter().any(|v| !v.is_finite() || *v < 0.0) || (p.iter().sum::<f64>() - 1.0).abs() > 1e-9 {
            return Err(format!(
                "goal shares cur {} / traj {} / random {} must be non-negative and sum to 1",
                p[0], p[1], p[2]
            ));
        }
        match self.offset {
            Offset::Geometric { discount } if !(discount > 0.0 && discount < 1.0) => {
                Err(format!("geometric goal offsets need a discount in (0, 1), got {discount}"))
            }
            _ => Ok(()),
        }
    }

    fn sources(&self) -> usize {
        [self.p_cur, self.p_traj, self.p_random].iter().filter(|&&p| p > 0.0).count()
    }
}

/// One batch of goal-conditioned transitions, column-major: `obs` / `next_obs`
/// `[obs_dim x B]`, `goals` `[goal_dim x B]`, `actions` `[act_dim x B]`, `rewards` and `masks`
/// `[B]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GoalBatch {
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub goals: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub masks: Vec<f32>,
}

impl GoalBatch {
    pub fn clear(&mut self) {
        for v in
            [&mut self.obs, &mut self.next_obs, &mut self.goals, &mut self.actions, &mut self.rewards, &mut self.masks]
        {
            v.clear();
        }
    }

    /// Rows in the batch.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Appends the rows of `other` (a batch of the same widths).
    pub fn append(&mut self, other: &GoalBatch) {
        self.obs.extend_from_slice(&other.obs);
        self.next_obs.extend_from_slice(&other.next_obs);
        self.goals.extend_from_slice(&other.goals);
        self.actions.extend_from_slice(&other.actions);
        self.rewards.extend_from_slice(&other.rewards);
        self.masks.extend_from_slice(&other.masks);
    }

    /// Appends row `t`'s state, next state and action.
    pub fn push_transition(&mut self, dataset: &Dataset, t: usize) {
        self.obs.extend_from_slice(dataset.observation(t));
        self.next_obs.extend_from_slice(dataset.observation(t + 1));
        self.actions.extend_from_slice(&dataset.actions[t * dataset.act_dim..(t + 1) * dataset.act_dim]);
    }
}

/// Samples goal-relabelled batches from one dataset.
pub struct GoalSampler {
    episodes: Episodes,
    /// Rows with a next row in their episode (the transitions there are).
    starts: Vec<usize>,
    goal_dim: usize,
}

impl GoalSampler {
    /// A sampler whose goals are the first `goal_dim` entries of a row's observation.
    pub fn new(dataset: &Dataset, goal_dim: usize) -> Result<GoalSampler, String> {
        if goal_dim == 0 || goal_dim > dataset.obs_dim {
            return Err(format!("goal width {goal_dim}: expected 1 to the observation's {}", dataset.obs_dim));
        }
        let episodes = Episodes::new(dataset);
        let starts: Vec<usize> = (0..dataset.len()).filter(|&t| t + 1 < episodes.end(t)).collect();
        if starts.is_empty() {
            return Err("the dataset has no transitions (every episode is one row long)".into());
        }
        Ok(GoalSampler { episodes, starts, goal_dim })
    }

    /// The rows a transition can start at.
    pub fn starts(&self) -> &[usize] {
        &self.starts
    }

    /// The last row of `t`'s trajectory.
    pub fn last_row(&self, t: usize) -> usize {
        self.episodes.end(t) - 1
    }

    /// A uniformly drawn transition row.
    pub fn transition_row(&self, rng: &mut Rng) -> usize {
        self.starts[rng.below(self.starts.len())]
    }

    /// The goal row for transition row `t` under `mix` (see the module comment for the
    /// draws); `rows` is the dataset's length.
    pub fn goal_row(&self, t: usize, rows: usize, mix: &GoalMix, rng: &mut Rng) -> usize {
        let trajectory = |rng: &mut Rng| {
            let k = match mix.offset {
                Offset::Geometric { discount } => 1 + ((1.0 - rng.next_f64()).ln() / discount.ln()).floor() as usize,
                Offset::Within { horizon } => 1 + rng.below(horizon.max(1)),
                Offset::ToEnd => 1 + rng.below((self.last_row(t) - t).max(1)),
            };
            (t + k).min(self.last_row(t))
        };
        if mix.sources() <= 1 {
            return if mix.p_cur > 0.0 {
                t
            } else if mix.p_random > 0.0 {
                rng.below(rows)
            } else {
                trajectory(rng)
            };
        }
        let u = rng.next_f64();
        if u < mix.p_cur {
            t
        } else if u < mix.p_cur + mix.p_traj {
            trajectory(rng)
        } else {
            rng.below(rows)
        }
    }

    /// The subgoal row of transition row `t`: `steps` ahead, clamped to its trajectory's end.
    pub fn subgoal_row(&self, t: usize, steps: usize) -> usize {
        (t + steps).min(self.last_row(t))
    }

    /// Row `row`'s goal: the first `goal_dim` entries of its observation.
    pub fn goal_of<'a>(&self, dataset: &'a Dataset, row: usize) -> &'a [f32] {
        &dataset.observation(row)[..self.goal_dim]
    }

    /// Fills `batch` with `n` relabelled transitions.
    pub fn fill(&self, dataset: &Dataset, n: usize, mix: &GoalMix, rng: &mut Rng, batch: &mut GoalBatch) {
        batch.clear();
        for _ in 0..n {
            let t = self.transition_row(rng);
            let g = self.goal_row(t, dataset.len(), mix, rng);
            batch.push_transition(dataset, t);
            batch.goals.extend_from_slice(self.goal_of(dataset, g));
            let success = g == t;
            batch.rewards.push(if success { 0.0 } else { -1.0 });
            batch.masks.push(if success { 0.0 } else { 1.0 });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two episodes on a line: x = 0..=5 forward (action +1), then 5..=0 back (action -1).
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

    /// A long single episode, so that geometric offsets are rarely clamped.
    fn long_dataset(rows: usize) -> Dataset {
        let mut terminals = vec![0.0; rows];
        terminals[rows - 1] = 1.0;
        Dataset {
            obs_dim: 1,
            act_dim: 1,
            observations: (0..rows).map(|x| x as f32).collect(),
            actions: vec![0.0; rows],
            terminals,
            goals: vec![0.0; 2 * rows],
            qpos: None,
            qvel: None,
            metadata: serde_json::json!({}),
        }
    }

    #[test]
    fn the_three_sources_take_their_shares_and_offsets_are_geometric() {
        let d = long_dataset(100_000);
        let s = GoalSampler::new(&d, 1).unwrap();
        let mix = GoalMix::value(0.9);
        let mut rng = Rng::new(7);
        let n = 200_000;
        let (mut cur, mut traj, mut offsets) = (0usize, 0usize, Vec::new());
        for _ in 0..n {
            let t = rng.below(50_000);
            // Tell the sources apart by where the goal lies: a trajectory goal is ahead by
            // fewer than 100 rows (P(k >= 100) = 0.9^99, 3e-5), a random one anywhere.
            let g = s.goal_row(t, d.len(), &mix, &mut rng);
            if g == t {
                cur += 1;
            } else if g > t && g - t < 100 {
                traj += 1;
                offsets.push((g - t) as f64);
            }
        }
        let random = n - cur - traj;
        let share = |k: usize| k as f64 / n as f64;
        // Binomial standard errors at n = 200,000 are about 0.001; 0.006 is six of them. A
        // random goal lands within 100 rows ahead with probability 0.001, so it moves about
        // 0.0003 of the share to `traj` (and adds about 0.03 to the mean offset).
        assert!((share(cur) - 0.2).abs() < 0.006, "cur share {}", share(cur));
        assert!((share(traj) - 0.5).abs() < 0.006, "traj share {}", share(traj));
        assert!((share(random) - 0.3).abs() < 0.006, "random share {}", share(random));
        // Geometric with p = 0.1: mean 1 / p = 10, P(k = 1) = 0.1.
        let mean = offsets.iter().sum::<f64>() / offsets.len() as f64;
        assert!((mean - 10.0).abs() < 0.3, "mean offset {mean}");
        let ones = offsets.iter().filter(|&&k| k == 1.0).count() as f64 / offsets.len() as f64;
        assert!((ones - 0.1).abs() < 0.006, "P(offset = 1) = {ones}");
        assert!(offsets.iter().all(|&k| k >= 1.0));
    }

    #[test]
    fn goals_rewards_and_masks_follow_ogbench() {
        let d = line_dataset();
        let s = GoalSampler::new(&d, 2).unwrap();
        assert_eq!(s.starts(), &[0, 1, 2, 3, 4, 6, 7, 8, 9, 10], "every row with a next row in its episode");
        let mut b = GoalBatch::default();
        let n = 4000;
        s.fill(&d, n, &GoalMix::value(0.9), &mut Rng::new(1), &mut b);
        assert_eq!((b.len(), b.goals.len(), b.obs.len()), (n, 2 * n, 2 * n));
        let reached = b.rewards.iter().filter(|&&r| r == 0.0).count() as f64 / n as f64;
        assert!(
            (0.18..0.30).contains(&reached),
            "about 20% of value goals are the state itself (plus random hits): {reached}"
        );
        for i in 0..n {
            let success = b.rewards[i] == 0.0;
            assert_eq!(b.masks[i], if success { 0.0 } else { 1.0 });
            if success {
                assert_eq!(b.goals[2 * i], b.obs[2 * i], "a reached goal is the state's own position");
            }
            assert_eq!(b.next_obs[2 * i], b.obs[2 * i] + b.actions[i], "the next state follows the action");
        }
        s.fill(&d, n, &GoalMix::actor_within(2), &mut Rng::new(2), &mut b);
        for i in 0..n {
            // Actor goals lie 1..=2 steps ahead on the same trajectory (clamped to its end).
            let (x, g, a) = (b.obs[2 * i], b.goals[2 * i], b.actions[i]);
            let ahead = (g - x) * a;
            assert!((1.0..=2.0).contains(&ahead), "x {x} goal {g} action {a}");
            assert_eq!((b.rewards[i], b.masks[i]), (-1.0, 1.0));
        }
        // Goals anywhere later on the trajectory: every later row, none earlier.
        let (mut seen, mut rng) = ([0usize; 12], Rng::new(4));
        for _ in 0..4000 {
            seen[s.goal_row(1, d.len(), &GoalMix::actor_to_end(), &mut rng)] += 1;
        }
        assert_eq!(seen.iter().enumerate().filter(|(_, &n)| n > 0).map(|(r, _)| r).collect::<Vec<_>>(), [2, 3, 4, 5]);
        assert!(seen[2..6].iter().all(|&n| (850..1150).contains(&n)), "uniform: {seen:?}");
        // Subgoals: `steps` ahead, clamped to the trajectory's last row.
        assert_eq!((s.subgoal_row(0, 3), s.subgoal_row(3, 3), s.subgoal_row(6, 25)), (3, 5, 11));
        // A narrower goal keeps the first entries.
        let s1 = GoalSampler::new(&d, 1).unwrap();
        s1.fill(&d, 10, &GoalMix::value(0.9), &mut Rng::new(3), &mut b);
        assert_eq!(b.goals.len(), 10);
    }

    #[test]
    fn bad_settings_are_refused() {
        let d = line_dataset();
        assert!(GoalSampler::new(&d, 3).err().unwrap().contains("goal width 3"));
        assert!(GoalSampler::new(&d, 0).is_err());
        let bad = GoalMix { p_cur: 0.5, p_traj: 0.6, p_random: 0.0, offset: Offset::Within { horizon: 1 } };
        assert!(bad.check().unwrap_err().contains("sum to 1"));
        assert!(GoalMix::value(1.0).check().is_err());
        assert!(GoalMix::value(0.99).check().is_ok());
    }
}
