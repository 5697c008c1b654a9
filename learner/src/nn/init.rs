//! Weight initialisation schemes for the MLPs: PyTorch's (qphil's default) and flax's as
//! OGBench's agents use it, so an agent can start where OGBench's starts.

use qphil_data::rng::Rng;

use super::mlp::{Ensemble, Mlp};
use super::Float;

/// How an agent's MLPs start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Init {
    /// PyTorch's `nn.Linear`: weights and biases U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    #[default]
    Torch,
    /// OGBench's `default_init`: flax `variance_scaling(scale, "fan_avg", "uniform")` weights,
    /// U(-sqrt(3 scale / fan_avg), +sqrt(3 scale / fan_avg)) with fan_avg = (in + out) / 2,
    /// zero biases; an actor's output layer has scale 0.01 (`final_fc_init_scale`).
    Flax,
}

/// The scale OGBench gives an actor's output layer (`GCActor.final_fc_init_scale`).
pub const FLAX_ACTOR_OUTPUT_SCALE: f64 = 1e-2;

/// The bound flax's `variance_scaling(scale, "fan_avg", "uniform")` draws a layer's weights
/// within: sqrt(3 scale / fan_avg), fan_avg = (inputs + outputs) / 2.
pub fn flax_limit(inputs: usize, outputs: usize, scale: f64) -> f64 {
    (3.0 * scale / ((inputs + outputs) as f64 / 2.0)).sqrt()
}

/// For `skip_serializing_if`: PyTorch's scheme, what settings saved before the knob used, is
/// left out of saved settings (so a missing key reads as torch).
pub fn hide_init(v: &Init) -> bool {
    crate::config::hide(*v == Init::Torch)
}

impl Mlp {
    /// Redraws every layer of the MLP in `params` as flax's `default_init` does (see
    /// [`Init::Flax`]); the last layer gets `output_scale`, the others scale 1. LayerNorms
    /// keep their (1, 0) start.
    pub fn init_flax<T: Float>(&self, params: &mut [T], output_scale: f64, rng: &mut Rng) {
        let last = self.linears().len() - 1;
        for (k, l) in self.linears().iter().enumerate() {
            let scale = if k == last { output_scale } else { 1.0 };
            let limit = flax_limit(l.inputs, l.outputs, scale);
            let w = l.inputs * l.outputs;
            for v in &mut params[l.offset..l.offset + w] {
                *v = T::from_f64(rng.uniform(-limit, limit));
            }
            params[l.offset + w..l.offset + w + l.outputs].fill(T::zero());
        }
    }
}

impl Ensemble {
    /// [`Mlp::init_flax`] for every member, each with its own draws.
    pub fn init_flax<T: Float>(&self, params: &mut [T], output_scale: f64, rng: &mut Rng) {
        for m in &self.members {
            m.init_flax(params, output_scale, rng);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::activation::Activation;
    use crate::nn::mlp::MlpConfig;
    use crate::nn::Params;

    #[test]
    fn flax_init_draws_fan_average_weights_and_zero_biases() {
        let mut rng = Rng::new(3);
        let mut p = Params::<f32>::new();
        let config = MlpConfig { widths: vec![300, 100, 4], activation: Activation::Gelu, layer_norm: true };
        let mlp = Mlp::new(&mut p, config, &mut rng);
        mlp.init_flax(&mut p.values, 0.01, &mut rng);
        for (k, l) in mlp.linears().iter().enumerate() {
            let scale = if k == 1 { 0.01 } else { 1.0 };
            let limit = flax_limit(l.inputs, l.outputs, scale) as f32;
            let w = &p.values[l.offset..l.offset + l.inputs * l.outputs];
            let b = &p.values[l.offset + w.len()..l.offset + w.len() + l.outputs];
            assert!(b.iter().all(|&v| v == 0.0), "layer {k}: biases start at zero");
            let max = w.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(max <= limit && max > 0.95 * limit, "layer {k}: max |w| {max} against the limit {limit}");
            // A uniform on (-limit, limit) has variance limit^2 / 3 = scale / fan_avg.
            let var = w.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / w.len() as f64;
            let want = scale / ((l.inputs + l.outputs) as f64 / 2.0);
            assert!((var / want - 1.0).abs() < 0.1, "layer {k}: variance {var} against {want}");
        }
        // The LayerNorm keeps gamma 1 and beta 0.
        let n = &mlp.norms()[0];
        assert!(p.values[n.offset..n.offset + 100].iter().all(|&v| v == 1.0));
        assert!(p.values[n.offset + 100..n.offset + 200].iter().all(|&v| v == 0.0));
    }
}
