//! LayerNorm over the feature dimension of each sample: y = (x - mean) / sqrt(var + eps) *
//! gamma + beta, gamma and beta `[features]` in the flat buffer (initialised to 1 and 0).

use super::{Float, Params};

#[derive(Clone, Debug, PartialEq)]
pub struct LayerNorm {
    pub features: usize,
    pub offset: usize,
    pub eps: f64,
}

impl LayerNorm {
    pub fn new<T: Float>(params: &mut Params<T>, features: usize) -> LayerNorm {
        let offset = params.alloc(2 * features);
        params.values[offset..offset + features].iter_mut().for_each(|g| *g = T::one());
        LayerNorm { features, offset, eps: 1e-5 }
    }

    pub fn num_params(&self) -> usize {
        2 * self.features
    }

    fn stats<T: Float>(&self, col: &[T]) -> (T, T) {
        let n = T::from_f64(self.features as f64);
        let mean = col.iter().fold(T::zero(), |a, &v| a + v) / n;
        let var = col.iter().fold(T::zero(), |a, &v| a + (v - mean) * (v - mean)) / n;
        (mean, T::one() / (var + T::from_f64(self.eps)).sqrt())
    }

    pub fn forward<T: Float>(&self, params: &[T], x: &[T], batch: usize, y: &mut [T]) {
        let f = self.features;
        let (gamma, beta) = params[self.offset..self.offset + 2 * f].split_at(f);
        for j in 0..batch {
            let xc = &x[j * f..(j + 1) * f];
            let (mean, rstd) = self.stats(xc);
            for i in 0..f {
                y[j * f + i] = (xc[i] - mean) * rstd * gamma[i] + beta[i];
            }
        }
    }

    /// Accumulates dgamma, dbeta; writes dx.
    pub fn backward<T: Float>(&self, params: &[T], grads: &mut [T], x: &[T], dy: &[T], batch: usize, dx: &mut [T]) {
        let f = self.features;
        let gamma = &params[self.offset..self.offset + f];
        let (ggamma, gbeta) = grads[self.offset..self.offset + 2 * f].split_at_mut(f);
        let n = T::from_f64(f as f64);
        for j in 0..batch {
            let xc = &x[j * f..(j + 1) * f];
            let dyc = &dy[j * f..(j + 1) * f];
            let (mean, rstd) = self.stats(xc);
            // xhat = (x - mean) rstd; dxhat = dy gamma;
            // dx = rstd (dxhat - mean(dxhat) - xhat mean(dxhat xhat)).
            let (mut s1, mut s2) = (T::zero(), T::zero());
            for i in 0..f {
                let xhat = (xc[i] - mean) * rstd;
                let dxhat = dyc[i] * gamma[i];
                s1 += dxhat;
                s2 += dxhat * xhat;
                ggamma[i] += dyc[i] * xhat;
                gbeta[i] += dyc[i];
            }
            let (m1, m2) = (s1 / n, s2 / n);
            for i in 0..f {
                let xhat = (xc[i] - mean) * rstd;
                dx[j * f + i] = rstd * (dyc[i] * gamma[i] - m1 - xhat * m2);
            }
        }
    }
}

/// Checkpoint layout: `NAME.weight` (gamma) and `NAME.bias` (beta), [features].
impl LayerNorm {
    pub fn tensor_shapes(&self, name: &str) -> Vec<(String, Vec<usize>)> {
        vec![(format!("{name}.weight"), vec![self.features]), (format!("{name}.bias"), vec![self.features])]
    }

    pub fn tensors(&self, params: &[f32], name: &str) -> Vec<super::checkpoint::Tensor> {
        let f = self.features;
        vec![
            super::checkpoint::Tensor { name: format!("{name}.weight"), shape: vec![f], data: params[self.offset..self.offset + f].to_vec() },
            super::checkpoint::Tensor { name: format!("{name}.bias"), shape: vec![f], data: params[self.offset + f..self.offset + 2 * f].to_vec() },
        ]
    }

    pub fn load(&self, params: &mut [f32], tensors: &std::collections::BTreeMap<String, super::checkpoint::Tensor>, name: &str) {
        let f = self.features;
        params[self.offset..self.offset + f].copy_from_slice(&tensors[&format!("{name}.weight")].data);
        params[self.offset + f..self.offset + 2 * f].copy_from_slice(&tensors[&format!("{name}.bias")].data);
    }
}
