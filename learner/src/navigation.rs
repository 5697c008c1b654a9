//! The QPHIL agent at run time: tokenize the start and the goal, plan the landmarks once,
//! follow them with the landmark policy, and inside the goal's landmark hand over to the
//! goal policy.
//!
//! Following a plan: the agent's current landmark is the token of its position. When that
//! token appears further along the plan, the agent has reached that landmark and targets
//! the one after it (landmarks skipped on the way count as passed). An agent that falls back
//! into an earlier landmark of its plan keeps its target by default; with `step_back` it
//! targets the landmark after the one it is in, the kind of goal the landmark policy was
//! trained on (the next landmark, not one several landmarks on). The landmark policy is
//! given the target landmark's centroid, or the gateway into it from the agent's landmark,
//! as its goal (the one it was trained with: [`LandmarkGoal`]). A plan that stopped short of the goal
//! is followed to its end, then the goal landmark is the target. With replanning on, an
//! agent whose landmark is in none of its plan's landmarks plans again from where it is:
//! greedily (`1`) or as the shortest of 10 plans sampled at temperature 1 (`10`). With
//! `approach_step` the goal policy, farther from the goal than that, is given the point that
//! far along the straight line to the goal: its actor was trained on near goals only.

use std::sync::Arc;

use qphil_data::rng::{derive_seed, Rng};
use serde::{Deserialize, Serialize};

use crate::agents::{EpisodePlan, SlotPolicy};

use crate::iql::GoalPolicy;
use crate::landmarks::{LandmarkGoal, Landmarks};
use crate::nn::mlp::MlpCache;
use crate::planner::{Plan, Planner};
use crate::quantizer::Tokenizer;

/// When to plan again.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Replan {
    /// Plan once, at the start (the paper's default).
    #[default]
    #[serde(rename = "off")]
    Off,
    /// Off the plan: one greedy plan from the current landmark.
    #[serde(rename = "1")]
    One,
    /// Off the plan: the shortest of 10 sampled plans that reach the goal.
    #[serde(rename = "10")]
    ShortestOf10,
}

impl std::str::FromStr for Replan {
    type Err = String;
    fn from_str(s: &str) -> Result<Replan, String> {
        match s {
            "off" => Ok(Replan::Off),
            "1" => Ok(Replan::One),
            "10" => Ok(Replan::ShortestOf10),
            _ => Err(format!("replanning `{s}`: expected off, 1 or 10")),
        }
    }
}

/// Settings of the agent at run time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct AgentConfig {
    pub replan: Replan,
    /// Graph-constrained planning: each next landmark only among those the dataset steps
    /// to from the current one (not in the paper; off by default).
    pub constrain_plans: bool,
    /// Once inside the goal's landmark, keep the goal policy even if the agent drifts out
    /// of it (otherwise the landmark policy pulls it back toward the landmark's centroid).
    /// Off by default: it helped the point mass on 12 of 14 checkpoints and cost the ant
    /// 10 points (RESULTS.md).
    pub keep_goal_policy: bool,
    /// Back in an earlier landmark of its plan, the agent targets the landmark after that
    /// one (off: the one after the furthest landmark it reached).
    pub step_back: bool,
    /// The goal policy's reach in metres: farther from the goal, it is given the point this
    /// far along the straight line to the goal instead (0: the goal itself, always). Its
    /// actor was trained on goals at most `actor_goal_horizon` steps ahead (about 1.6 m at
    /// 25), and a landmark spans a few metres (RESULTS.md, 2026-12-24).
    pub approach_step: f64,
}

impl AgentConfig {
    /// Refuses settings the agent cannot act with: a reach that is negative or not finite.
    pub fn check(&self) -> Result<(), String> {
        let m = self.approach_step;
        if !(m.is_finite() && m >= 0.0) {
            return Err(format!(
                "the goal policy's reach (approach_step) is {m}: expected 0 (off) or a positive number of metres"
            ));
        }
        Ok(())
    }

    /// The agent's name in `results.json`: its folder and how it acts.
    pub fn describe(&self, dir: &str) -> String {
        format!(
            "qphil {dir} (replan {}{})",
            serde_json::to_value(self.replan).unwrap().as_str().unwrap_or("?"),
            if self.constrain_plans { ", constrained plans" } else { "" }
        ) + if self.keep_goal_policy { ", goal policy kept" } else { "" }
            + if self.step_back { ", stepping back" } else { "" }
            + &if self.approach_step > 0.0 {
                format!(", goal policy reach {} m", self.approach_step)
            } else {
                String::new()
            }
    }
}

/// A trained QPHIL agent.
pub struct Agent {
    pub landmarks: Landmarks,
    pub planner: Planner,
    pub landmark_policy: GoalPolicy,
    pub goal_policy: GoalPolicy,
    /// The position standing for a target landmark, as in the landmark policy's training.
    pub landmark_goal: LandmarkGoal,
    pub config: AgentConfig,
}

/// One episode's progress along its plan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub goal: [f32; 2],
    pub goal_token: u32,
    /// None until the first step plans.
    pub plan: Option<Plan>,
    /// Index in the plan of the landmark the agent counts itself in: the furthest one it
    /// reached, or with `step_back` the one it fell back into.
    pub at: usize,
    /// Index in the plan of the furthest landmark reached.
    #[serde(default)]
    pub furthest: usize,
    /// The plan landmarks reached after the start's, in order (the goal's included).
    pub reached: Vec<u32>,
    pub replans: u32,
    /// Whether the agent has been inside the goal's landmark.
    pub in_goal_landmark: bool,
}

impl Episode {
    /// Moves the agent's place along its plan for its current landmark `tok`: a landmark
    /// further along than the furthest reached is reached (the ones skipped count as
    /// passed); with `step_back`, one at or before it becomes the agent's place again.
    /// A landmark off the plan changes nothing.
    pub fn follow(&mut self, tok: u32, step_back: bool) {
        let Some(plan) = &self.plan else { return };
        if let Some(p) = plan.landmarks[self.furthest + 1..].iter().position(|&t| t == tok) {
            self.furthest += 1 + p;
            self.at = self.furthest;
            self.reached.push(tok);
        } else if step_back {
            if let Some(k) = plan.landmarks[..=self.furthest].iter().rposition(|&t| t == tok) {
                self.at = k;
            }
        }
    }
}

/// Buffers of [`Agent::act`], reused between calls.
#[derive(Default)]
pub struct ActScratch {
    xy: Vec<[f64; 2]>,
    tokens: Vec<u32>,
    /// Rows for each policy this call, with the goal position each is sent to.
    landmark_rows: Vec<(usize, [f32; 2])>,
    goal_rows: Vec<(usize, [f32; 2])>,
    obs: Vec<f32>,
    goals: Vec<f32>,
    out: Vec<f32>,
    input: Vec<f32>,
    cache: MlpCache<f32>,
}

impl Agent {
    /// A new episode toward `goal`.
    pub fn begin(&self, goal: [f64; 2]) -> Episode {
        Episode {
            goal: [goal[0] as f32, goal[1] as f32],
            goal_token: self.landmarks.tokenizer.token(goal),
            plan: None,
            at: 0,
            furthest: 0,
            reached: Vec::new(),
            replans: 0,
            in_goal_landmark: false,
        }
    }

    fn plan(&self, starts: &[u32], goals: &[u32], replan: bool, rngs: &mut [Rng]) -> Vec<Plan> {
        let edges = &self.landmarks.map.edges;
        let adjacent = |a: u32, b: u32| edges.contains(&(a, b));
        let allowed: Option<&dyn Fn(u32, u32) -> bool> =
            if self.config.constrain_plans { Some(&adjacent) } else { None };
        let temperature = self.planner.config.temperature;
        if !replan || self.config.replan != Replan::ShortestOf10 {
            return self.planner.plan_batch_within(starts, goals, allowed, temperature, rngs);
        }
        let mut best: Vec<Option<Plan>> = vec![None; starts.len()];
        for _ in 0..10 {
            for (b, p) in self
                .planner
                .plan_batch_within(starts, goals, allowed, temperature.max(1.0), rngs)
                .into_iter()
                .enumerate()
            {
                let better = match &best[b] {
                    None => true,
                    Some(q) => {
                        (p.reaches_goal, std::cmp::Reverse(p.landmarks.len()))
                            > (q.reaches_goal, std::cmp::Reverse(q.landmarks.len()))
                    }
                };
                if better {
                    best[b] = Some(p);
                }
            }
        }
        best.into_iter().map(|p| p.unwrap()).collect()
    }

    /// Actions `[act_dim x n]` for the running rows of `obs` `[obs_dim x n]`, one
    /// [`Episode`] and one random stream (for sampled plans) per row. Plans (in one batch)
    /// for rows that have none yet.
    pub fn act(
        &self,
        episodes: &mut [Episode],
        running: &[bool],
        obs: &[f32],
        actions: &mut [f32],
        rngs: &mut [Rng],
        s: &mut ActScratch,
    ) {
        let n = running.len();
        assert_eq!(rngs.len(), n, "one random stream per row");
        let (od, ad) = (self.goal_policy.obs_dim, self.goal_policy.act_dim);
        assert_eq!(obs.len(), n * od, "observations: expected {n} x {od}");
        s.xy.clear();
        s.xy.extend((0..n).map(|i| [obs[i * od] as f64, obs[i * od + 1] as f64]));
        s.tokens.resize(n, 0);
        self.landmarks.tokenizer.tokens_of(&s.xy, &mut s.tokens);
        // Plan where there is no plan yet, or (with replanning) where the agent is off it.
        for pass in [false, true] {
            let need: Vec<usize> = (0..n)
                .filter(|&i| running[i])
                .filter(|&i| {
                    let e = &episodes[i];
                    match &e.plan {
                        None => !pass,
                        Some(p) => {
                            pass && self.config.replan != Replan::Off
                                && s.tokens[i] != e.goal_token
                                && !p.landmarks.contains(&s.tokens[i])
                        }
                    }
                })
                .collect();
            if need.is_empty() {
                continue;
            }
            let starts: Vec<u32> = need.iter().map(|&i| s.tokens[i]).collect();
            let goals: Vec<u32> = need.iter().map(|&i| episodes[i].goal_token).collect();
            let mut streams: Vec<Rng> = need.iter().map(|&i| rngs[i].clone()).collect();
            let plans = self.plan(&starts, &goals, pass, &mut streams);
            for (&i, stream) in need.iter().zip(streams) {
                rngs[i] = stream;
            }
            for (&i, p) in need.iter().zip(plans) {
                let e = &mut episodes[i];
                e.replans += pass as u32;
                e.plan = Some(p);
                e.at = 0;
                e.furthest = 0;
            }
        }
        // Advance along the plans; pick each row's policy and goal.
        s.landmark_rows.clear();
        s.goal_rows.clear();
        for i in (0..n).filter(|&i| running[i]) {
            let e = &mut episodes[i];
            let tok = s.tokens[i];
            if tok == e.goal_token || (e.in_goal_landmark && self.config.keep_goal_policy) {
                if !e.in_goal_landmark {
                    e.in_goal_landmark = true;
                    e.reached.push(e.goal_token);
                }
                s.goal_rows.push((i, approach(s.xy[i], e.goal, self.config.approach_step)));
                continue;
            }
            e.follow(tok, self.config.step_back);
            let plan = e.plan.as_ref().unwrap();
            let target = plan.landmarks.get(e.at + 1).copied().unwrap_or(e.goal_token);
            match self.landmarks.goal(self.landmark_goal, tok, target) {
                Some(c) => s.landmark_rows.push((i, [c[0] as f32, c[1] as f32])),
                // A landmark no data fell in has no centroid: aim at the goal itself.
                None => s.goal_rows.push((i, approach(s.xy[i], e.goal, self.config.approach_step))),
            }
        }
        let ActScratch { landmark_rows, goal_rows, obs: rows_obs, goals, out, input, cache, .. } = s;
        for (rows, policy) in [(&*landmark_rows, &self.landmark_policy), (&*goal_rows, &self.goal_policy)] {
            if rows.is_empty() {
                continue;
            }
            rows_obs.clear();
            goals.clear();
            for &(i, g) in rows {
                rows_obs.extend_from_slice(&obs[i * od..(i + 1) * od]);
                goals.extend_from_slice(&g);
            }
            out.resize(rows.len() * ad, 0.0);
            policy.act(rows_obs, goals, input, cache, out);
            for (k, &(i, _)) in rows.iter().enumerate() {
                actions[i * ad..(i + 1) * ad].copy_from_slice(&out[k * ad..(k + 1) * ad]);
            }
        }
    }
}

/// The goal policy's goal for an agent at `xy`: `goal`, or with `step` > 0 and the goal
/// farther than `step`, the point `step` metres from `xy` on the straight line to it.
fn approach(xy: [f64; 2], goal: [f32; 2], step: f64) -> [f32; 2] {
    let d = [goal[0] as f64 - xy[0], goal[1] as f64 - xy[1]];
    let r = d[0].hypot(d[1]);
    if step <= 0.0 || r <= step {
        return goal;
    }
    [(xy[0] + d[0] * step / r) as f32, (xy[1] + d[1] * step / r) as f32]
}

/// The index of the planning streams among the streams derived from an evaluation's seed.
const PLANNING_STREAMS: u64 = 0x706c_616e;

/// A trained QPHIL agent driving env slots at evaluation: each slot keeps its episode's plan;
/// one call per batch tokenizes, plans the slots that just started (in one batch) and runs
/// the landmark and goal policies batched.
pub struct SlotAgent {
    agent: Arc<Agent>,
    episodes: Vec<Episode>,
    /// Each slot's stream for sampled plans, seeded by its task (so a task's plans do not
    /// depend on the batch or worker it runs in).
    rngs: Vec<Rng>,
    /// The seed the per-task planning streams derive from.
    planning_seed: u64,
    scratch: ActScratch,
}

impl SlotAgent {
    /// `agent` on `slots` env slots, for an evaluation with `seed`.
    pub fn new(agent: Arc<Agent>, slots: usize, seed: u64) -> SlotAgent {
        let blank = agent.begin([0.0, 0.0]);
        SlotAgent {
            agent,
            episodes: vec![blank; slots],
            rngs: vec![Rng::new(seed); slots],
            planning_seed: derive_seed(seed, PLANNING_STREAMS),
            scratch: ActScratch::default(),
        }
    }
}

impl SlotAgent {
    /// Acts with `agent` from now on, keeping every slot's episode (fine-tuning's policy
    /// snapshots: the tokenizer and the planner are the same, so the plans stay valid).
    pub fn set_agent(&mut self, agent: Arc<Agent>) {
        self.agent = agent;
    }
}

impl SlotPolicy for SlotAgent {
    fn start(&mut self, slot: usize, task_id: u64, goal: [f64; 2]) {
        self.episodes[slot] = self.agent.begin(goal);
        self.rngs[slot] = Rng::new(derive_seed(self.planning_seed, task_id));
    }

    fn act_batch(&mut self, first: usize, running: &[bool], obs: &[f32], actions: &mut [f32]) {
        let n = running.len();
        let (episodes, rngs) = (&mut self.episodes[first..first + n], &mut self.rngs[first..first + n]);
        self.agent.act(episodes, running, obs, actions, rngs, &mut self.scratch);
    }

    fn finish(&mut self, slot: usize, final_position: [f32; 2]) -> Option<EpisodePlan> {
        let e = &self.episodes[slot];
        let plan = e.plan.as_ref()?;
        let end = [final_position[0] as f64, final_position[1] as f64];
        let end_token = self.agent.landmarks.tokenizer.token(end);
        Some(EpisodePlan {
            landmarks: plan.landmarks.clone(),
            valid: self.agent.landmarks.map.plan_is_valid(&plan.landmarks),
            reaches_goal: plan.reaches_goal,
            landmarks_reached: e.reached.clone(),
            replans: e.replans,
            ended_in_goal_landmark: end_token == e.goal_token,
            final_landmark: Some(end_token),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_goal_policy_aims_at_most_its_reach_ahead() {
        // Off, or within reach: the goal itself.
        assert_eq!(approach([1.0, 1.0], [4.0, 5.0], 0.0), [4.0, 5.0]);
        assert_eq!(approach([1.0, 1.0], [4.0, 5.0], 5.0), [4.0, 5.0]);
        // 5 m away with a 2 m reach: 2 m along the line to it.
        let g = approach([1.0, 1.0], [4.0, 5.0], 2.0);
        assert!((g[0] - 2.2).abs() < 1e-6 && (g[1] - 2.6).abs() < 1e-6, "{g:?}");
    }

    fn on_plan(landmarks: Vec<u32>) -> Episode {
        let plan = Plan { landmarks, reaches_goal: true };
        Episode {
            goal: [0.0, 0.0],
            goal_token: 9,
            plan: Some(plan),
            at: 0,
            furthest: 0,
            reached: vec![],
            replans: 0,
            in_goal_landmark: false,
        }
    }

    #[test]
    fn following_a_plan_counts_skipped_landmarks_as_passed() {
        for step_back in [false, true] {
            let mut e = on_plan(vec![1, 2, 3, 4, 9]);
            e.follow(1, step_back);
            assert_eq!((e.at, e.furthest), (0, 0), "still in the start's landmark");
            e.follow(3, step_back);
            assert_eq!((e.at, e.furthest, e.reached.clone()), (2, 2, vec![3]), "2 skipped");
            e.follow(7, step_back);
            assert_eq!((e.at, e.furthest), (2, 2), "off the plan: nothing moves");
        }
    }

    #[test]
    fn stepping_back_targets_the_landmark_after_the_one_fallen_back_into() {
        let mut kept = on_plan(vec![1, 2, 3, 4, 9]);
        let mut back = kept.clone();
        for tok in [2, 3, 1] {
            kept.follow(tok, false);
            back.follow(tok, true);
        }
        assert_eq!((kept.at, kept.furthest), (2, 2), "by default the target stays 4");
        assert_eq!((back.at, back.furthest), (0, 2), "stepped back: the target is 2 again");
        // Walking forward again moves the place without counting landmarks twice.
        back.follow(2, true);
        assert_eq!((back.at, back.furthest, back.reached.clone()), (1, 2, vec![2, 3]));
        back.follow(3, true);
        assert_eq!((back.at, back.furthest), (2, 2));
        back.follow(4, true);
        assert_eq!((back.at, back.furthest, back.reached.clone()), (3, 3, vec![2, 3, 4]));
        assert_eq!(kept.reached, vec![2, 3]);
    }
}
