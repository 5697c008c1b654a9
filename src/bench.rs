//! `qphil bench sim`: env steps per second of a batch of envs under uniformly random
//! actions, through the same batch path the runtime uses (tasks reset as episodes end).

use std::sync::Arc;
use std::time::Instant;

use ipc_schemas::EnvStatus;
use qphil_data::rng::Rng;
use serde::Serialize;
use sim_workers::{sample_tasks, EnvBatch, EnvSpec, TaskSet};

#[derive(Debug, Serialize)]
pub struct SimBench {
    pub env: String,
    pub physics: String,
    pub envs: usize,
    pub steps_per_env: usize,
    pub solver_iterations: Option<usize>,
    pub pgs_iterations: Option<usize>,
    pub stabilization_iterations: Option<usize>,
    pub merge_walls: Option<bool>,
    pub wall_boxes: Option<usize>,
    pub seconds: f64,
    pub env_steps_per_s: f64,
    pub physics_steps_per_s: f64,
    pub us_per_env_step: f64,
    pub episodes_reset: usize,
    pub physics_errors: usize,
    /// Ant fidelity over the run: worst joint-limit overshoot (deg), torso height band (m)
    /// after the first 20 steps of each episode, and steps with the torso upside down.
    pub max_limit_overshoot_deg: Option<f32>,
    /// 99th and 99.9th percentiles of the per-step worst overshoot (deg, 0 within limits).
    pub overshoot_p99_deg: Option<f32>,
    pub overshoot_p999_deg: Option<f32>,
    /// Steps whose worst overshoot exceeds 5 degrees.
    pub steps_over_5_deg: Option<usize>,
    pub torso_z_band: Option<[f32; 2]>,
    pub flipped_steps: Option<usize>,
}

/// Runs `steps` batch steps of `envs` envs. Resets are timed too (they are part of the path).
pub fn sim(spec: Arc<EnvSpec>, envs: usize, steps: usize, seed: u64) -> Result<SimBench, String> {
    let (obs_dim, act_dim) = (spec.obs_dim(), spec.act_dim());
    let tasks = sample_tasks(&spec.maze, TaskSet::Random { count: envs + steps * envs / 100 + 16 }, seed)?;
    let mut next_task = tasks.iter().copied().cycle();
    let mut batch = EnvBatch::new(spec.clone(), envs);
    let mut obs = vec![0.0f32; envs * obs_dim];
    let mut status = vec![EnvStatus::default(); envs];
    let mut actions = vec![0.0f32; envs * act_dim];
    let mut rng = Rng::new(seed);
    let (mut resets, mut errors) = (0, 0);
    let wall_boxes = match spec.embodiment {
        sim_workers::Embodiment::Ant => Some(
            sim_workers::ant::Ant::new(&spec.maze, &spec.ant, &sim_workers::ant::AntState::rest(0.0, 0.0))
                .static_colliders()
                - 1,
        ),
        sim_workers::Embodiment::Point => None,
    };
    let is_ant = spec.embodiment == sim_workers::Embodiment::Ant;
    let mut fidelity = AntFidelity::default();
    let t0 = Instant::now();
    for i in 0..envs {
        batch.reset(i, next_task.next().unwrap(), &mut obs).map_err(|e| e.to_string())?;
    }
    for _ in 0..steps {
        for a in actions.iter_mut() {
            *a = rng.uniform(-1.0, 1.0) as f32;
        }
        batch.step(&actions, &mut obs, &mut status).map_err(|e| e.to_string())?;
        if is_ant {
            for (o, s) in obs.chunks_exact(obs_dim).zip(&status) {
                if s.steps > 20 && s.is_active() {
                    fidelity.observe(o);
                }
            }
        }
        for (i, s) in status.iter().enumerate() {
            if s.is_done() {
                errors += s.physics_error() as usize;
                resets += 1;
                batch.reset(i, next_task.next().unwrap(), &mut obs).map_err(|e| e.to_string())?;
            }
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    let n = (envs * steps) as f64;
    let mut sorted_overshoot = fidelity.per_step.clone();
    sorted_overshoot.sort_by(f32::total_cmp);
    Ok(SimBench {
        env: spec.name.clone(),
        physics: spec.physics_name().to_string(),
        envs,
        steps_per_env: steps,
        solver_iterations: is_ant.then_some(spec.ant.solver_iterations),
        pgs_iterations: is_ant.then_some(spec.ant.pgs_iterations),
        stabilization_iterations: is_ant.then_some(spec.ant.stabilization_iterations),
        merge_walls: is_ant.then_some(spec.ant.merge_walls),
        wall_boxes,
        seconds,
        env_steps_per_s: n / seconds,
        physics_steps_per_s: n * spec.frame_skip() as f64 / seconds,
        us_per_env_step: seconds * 1e6 / n,
        episodes_reset: resets,
        physics_errors: errors,
        max_limit_overshoot_deg: is_ant.then_some(fidelity.overshoot.to_degrees()),
        overshoot_p99_deg: is_ant.then(|| quantile(&sorted_overshoot, 0.99).to_degrees()),
        overshoot_p999_deg: is_ant.then(|| quantile(&sorted_overshoot, 0.999).to_degrees()),
        steps_over_5_deg: is_ant.then(|| fidelity.per_step.iter().filter(|o| o.to_degrees() > 5.0).count()),
        torso_z_band: is_ant.then_some([fidelity.z_min, fidelity.z_max]),
        flipped_steps: is_ant.then_some(fidelity.flipped),
    })
}

/// The `q` quantile of sorted values by nearest rank (0 for none).
pub(crate) fn quantile(sorted: &[f32], q: f64) -> f32 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

/// Running fidelity figures of ant observations (`bench sim` over a run, `bench stability`
/// per episode).
struct AntFidelity {
    overshoot: f32,
    /// Worst overshoot of each observed step (rad, 0 within limits).
    per_step: Vec<f32>,
    z_min: f32,
    z_max: f32,
    flipped: usize,
}

impl Default for AntFidelity {
    fn default() -> Self {
        AntFidelity { overshoot: 0.0, per_step: Vec::new(), z_min: f32::INFINITY, z_max: f32::NEG_INFINITY, flipped: 0 }
    }
}

impl AntFidelity {
    fn observe(&mut self, o: &[f32]) {
        let worst = sim_workers::ant::limit_overshoot(o);
        self.overshoot = self.overshoot.max(worst);
        self.per_step.push(worst);
        self.z_min = self.z_min.min(o[2]);
        self.z_max = self.z_max.max(o[2]);
        if sim_workers::ant::is_flipped(o) {
            self.flipped += 1;
        }
    }
}

/// `qphil bench nn`: the network core's training steps and inference latency, on the shapes
/// of `../shared/peers/torch_nn.py` (one thread, median over repetitions).
/// `qphil bench ipc`: learner <-> worker round trips.
pub mod ipc;
/// `qphil bench stability`: the ant's stability sweep.
pub mod stability;

pub mod nn {
    use learner::nn::activation::Activation;
    use learner::nn::adam::{Adam, AdamConfig};
    use learner::nn::gpt::{Gpt, GptCache, GptConfig};
    use learner::nn::loss::{cross_entropy, mse};
    use learner::nn::mlp::{Mlp, MlpCache, MlpConfig};
    use learner::nn::Params;
    use qphil_data::rng::Rng;
    use std::time::Instant;

    fn median_secs(mut f: impl FnMut(), warm: usize, reps: usize) -> f64 {
        for _ in 0..warm {
            f();
        }
        let mut ts: Vec<f64> = (0..reps)
            .map(|_| {
                let t0 = Instant::now();
                f();
                t0.elapsed().as_secs_f64()
            })
            .collect();
        ts.sort_by(|a, b| a.partial_cmp(b).unwrap());
        ts[ts.len() / 2]
    }

    fn mlp(width: usize, rng: &mut Rng, params: &mut Params<f32>) -> Mlp {
        Mlp::new(
            params,
            MlpConfig { widths: vec![58, width, width, width, 8], activation: Activation::Gelu, layer_norm: true },
            rng,
        )
    }

    /// Median ms of one MLP train step (forward, MSE, backward, Adam).
    pub fn mlp_train_ms(width: usize, batch: usize) -> f64 {
        let mut rng = Rng::new(0);
        let mut params = Params::<f32>::new();
        let net = mlp(width, &mut rng, &mut params);
        let mut opt = Adam::new(AdamConfig::default(), &params);
        let x: Vec<f32> = (0..58 * batch).map(|_| rng.normal() as f32).collect();
        let y: Vec<f32> = (0..8 * batch).map(|_| rng.normal() as f32).collect();
        let mut cache = MlpCache::default();
        let mut grad = vec![0.0f32; 8 * batch];
        1e3 * median_secs(
            || {
                params.zero_grad();
                let out = net.forward(&params.values, &x, batch, &mut cache);
                mse(out, &y, &mut grad);
                let Params { values, grads } = &mut params;
                net.backward(values, grads, &x, batch, &mut cache, &grad, None);
                opt.step(&mut params);
            },
            3,
            20,
        )
    }

    /// Median us of one MLP 512x3 forward pass at `batch`.
    pub fn mlp_infer_us(batch: usize) -> f64 {
        let mut rng = Rng::new(0);
        let mut params = Params::<f32>::new();
        let net = mlp(512, &mut rng, &mut params);
        let x: Vec<f32> = (0..58 * batch).map(|_| rng.normal() as f32).collect();
        let mut cache = MlpCache::default();
        1e6 * median_secs(
            || {
                std::hint::black_box(net.forward(&params.values, std::hint::black_box(&x), batch, &mut cache));
            },
            10,
            200,
        )
    }

    /// Median us of one forward pass of an inference copy (`bf16` or `int8`) of the MLP
    /// 512x3, batch 1.
    pub fn mlp_infer_copy_us(precision: &str) -> f64 {
        let mut rng = Rng::new(0);
        let mut params = Params::<f32>::new();
        let net = mlp(512, &mut rng, &mut params);
        let x: Vec<f32> = (0..58).map(|_| rng.normal() as f32).collect();
        type Forward<'a> = Box<dyn FnMut(&[f32]) -> f32 + 'a>;
        let mut forward: Forward = match precision {
            "bf16" => {
                let mut copy = learner::nn::bf16::MlpBf16::new(&net, &params.values);
                Box::new(move |x| copy.forward(x)[0])
            }
            "int8" => {
                let mut copy = learner::nn::int8::MlpInt8::new(&net, &params.values);
                Box::new(move |x| copy.forward(x)[0])
            }
            other => panic!("no {other} inference copy"),
        };
        1e6 * median_secs(
            || {
                std::hint::black_box(forward(std::hint::black_box(&x)));
            },
            10,
            200,
        )
    }

    /// Median ms of one GPT train step (2 layers, d 128, 4 heads, vocab 64; AdamW).
    pub fn gpt_train_ms(batch: usize, ctx: usize) -> f64 {
        let mut rng = Rng::new(0);
        let mut params = Params::<f32>::new();
        let gpt = Gpt::new(&mut params, GptConfig { vocab: 64, context: ctx, dim: 128, heads: 4, layers: 2 }, &mut rng);
        let mut opt = Adam::new(AdamConfig { weight_decay: 0.01, ..Default::default() }, &params);
        let seqs: Vec<usize> = (0..batch * (ctx + 1)).map(|_| rng.below(64)).collect();
        let (mut inputs, mut targets) = (Vec::with_capacity(batch * ctx), Vec::with_capacity(batch * ctx));
        for b in 0..batch {
            inputs.extend_from_slice(&seqs[b * (ctx + 1)..b * (ctx + 1) + ctx]);
            targets.extend_from_slice(&seqs[b * (ctx + 1) + 1..(b + 1) * (ctx + 1)]);
        }
        let mut cache = GptCache::default();
        let mut dlogits = vec![0.0f32; 64 * batch * ctx];
        1e3 * median_secs(
            || {
                params.zero_grad();
                let logits = gpt.forward(&params.values, &inputs, batch, ctx, &mut cache);
                cross_entropy(logits, 64, &targets, &mut dlogits);
                let Params { values, grads } = &mut params;
                gpt.backward(values, grads, &inputs, batch, ctx, &mut cache, &dlogits);
                opt.step(&mut params);
            },
            2,
            10,
        )
    }
}
