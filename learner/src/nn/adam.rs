//! Adam and AdamW over a flat parameter buffer, with optional global-norm gradient clipping.

use super::{Float, Params};

#[derive(Clone, Debug, PartialEq)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay (AdamW); 0 gives Adam.
    pub weight_decay: f64,
    /// Rescale the gradients to this global L2 norm when they exceed it.
    pub clip_norm: Option<f64>,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig { lr: 3e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0, clip_norm: None }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Adam<T> {
    pub config: AdamConfig,
    m: Vec<T>,
    v: Vec<T>,
    t: u64,
}

impl<T: Float> Adam<T> {
    pub fn new(config: AdamConfig, params: &Params<T>) -> Adam<T> {
        Adam { config, m: vec![T::zero(); params.len()], v: vec![T::zero(); params.len()], t: 0 }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// The moments and the step count (for a checkpoint of a training run).
    pub fn state(&self) -> (&[T], &[T], u64) {
        (&self.m, &self.v, self.t)
    }

    /// Continues from [`Adam::state`]; refuses moments of another size.
    pub fn set_state(&mut self, m: Vec<T>, v: Vec<T>, t: u64) -> Result<(), String> {
        if m.len() != self.m.len() || v.len() != self.v.len() {
            return Err(format!(
                "optimiser state of {} / {} entries, the parameters have {}",
                m.len(),
                v.len(),
                self.m.len()
            ));
        }
        (self.m, self.v, self.t) = (m, v, t);
        Ok(())
    }

    /// One update from `params.grads` (which it leaves as they are).
    pub fn step(&mut self, params: &mut Params<T>) {
        assert_eq!(self.m.len(), params.len(), "optimizer and parameters differ in size");
        self.t += 1;
        let c = &self.config;
        let scale = match c.clip_norm {
            Some(max) => {
                let norm = params.grad_norm().to_f64();
                if norm > max {
                    max / norm
                } else {
                    1.0
                }
            }
            None => 1.0,
        };
        let (b1, b2) = (T::from_f64(c.beta1), T::from_f64(c.beta2));
        let bc1 = 1.0 - c.beta1.powi(self.t as i32);
        let bc2 = 1.0 - c.beta2.powi(self.t as i32);
        let step = T::from_f64(c.lr / bc1);
        let rbc2 = T::from_f64(1.0 / bc2.sqrt());
        let (eps, decay, scale) = (T::from_f64(c.eps), T::from_f64(1.0 - c.lr * c.weight_decay), T::from_f64(scale));
        let Params { values, grads } = params;
        let (m, v) = (&mut self.m, &mut self.v);
        super::simd::dispatch(
            #[inline(always)]
            || {
                for (((p, &g), m), v) in values.iter_mut().zip(grads.iter()).zip(m.iter_mut()).zip(v.iter_mut()) {
                    let g = g * scale;
                    *m = b1 * *m + (T::one() - b1) * g;
                    *v = b2 * *v + (T::one() - b2) * g * g;
                    *p = *p * decay - step * *m / (v.sqrt() * rbc2 + eps);
                }
            },
        );
    }
}
