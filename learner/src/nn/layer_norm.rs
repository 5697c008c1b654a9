//! LayerNorm over the feature dimension of each sample: y = (x - mean) / sqrt(var + eps) *
//! gamma + beta, gamma and beta `[features]` in the flat buffer (initialised to 1 and 0).

use super::{simd, Float, Params};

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

    #[inline(always)]
    fn stats<T: Float>(&self, col: &[T]) -> (T, T) {
        let n = T::from_f64(self.features as f64);
        let mean = simd::sum(col) / n;
        let var = simd::sum_sq_dev(col, mean) / n;
        (mean, T::one() / (var + T::from_f64(self.eps)).sqrt())
    }

    pub fn forward<T: Float>(&self, params: &[T], x: &[T], batch: usize, y: &mut [T]) {
        let f = self.features;
        simd::dispatch(
            #[inline(always)]
            || {
                for (xc, yc) in x[..batch * f].chunks_exact(f).zip(y[..batch * f].chunks_exact_mut(f)) {
                    self.forward_column(params, xc, yc);
                }
            },
        )
    }

    /// One sample's forward pass, for a caller already inside [`simd::dispatch`] (the
    /// column loop of [`LayerNorm::forward`], the same bits).
    #[inline(always)]
    pub(crate) fn forward_column<T: Float>(&self, params: &[T], xc: &[T], yc: &mut [T]) {
        let f = self.features;
        let (gamma, beta) = params[self.offset..self.offset + 2 * f].split_at(f);
        let (mean, rstd) = self.stats(xc);
        for (((y, &x), &g), &b) in yc.iter_mut().zip(xc).zip(gamma).zip(beta) {
            *y = (x - mean) * rstd * g + b;
        }
    }

    /// [`LayerNorm::forward_column`] in place (the same bits).
    #[inline(always)]
    pub(crate) fn forward_column_in_place<T: Float>(&self, params: &[T], col: &mut [T]) {
        let f = self.features;
        let (gamma, beta) = params[self.offset..self.offset + 2 * f].split_at(f);
        let (mean, rstd) = self.stats(col);
        for ((v, &g), &b) in col.iter_mut().zip(gamma).zip(beta) {
            *v = (*v - mean) * rstd * g + b;
        }
    }

    /// Accumulates dgamma, dbeta; writes dx.
    pub fn backward<T: Float>(&self, params: &[T], grads: &mut [T], x: &[T], dy: &[T], batch: usize, dx: &mut [T]) {
        let f = self.features;
        let (ggamma, gbeta) = grads[self.offset..self.offset + 2 * f].split_at_mut(f);
        self.backward_into(params, ggamma, gbeta, x, dy, batch, dx);
    }

    /// Writes dx alone, the same bits as [`LayerNorm::backward`]'s, for a pass whose
    /// parameter gradients nobody reads: `scratch` (at least 2 x features) takes them.
    pub fn input_gradient<T: Float>(
        &self,
        params: &[T],
        x: &[T],
        dy: &[T],
        batch: usize,
        dx: &mut [T],
        scratch: &mut [T],
    ) {
        let f = self.features;
        let (ggamma, gbeta) = scratch[..2 * f].split_at_mut(f);
        self.backward_into(params, ggamma, gbeta, x, dy, batch, dx);
    }

    /// The backward pass, accumulating dgamma and dbeta into the given slices.
    #[allow(clippy::too_many_arguments)]
    fn backward_into<T: Float>(
        &self,
        params: &[T],
        ggamma: &mut [T],
        gbeta: &mut [T],
        x: &[T],
        dy: &[T],
        batch: usize,
        dx: &mut [T],
    ) {
        let f = self.features;
        simd::dispatch(
            #[inline(always)]
            || {
                for ((xc, dyc), dxc) in x[..batch * f]
                    .chunks_exact(f)
                    .zip(dy[..batch * f].chunks_exact(f))
                    .zip(dx[..batch * f].chunks_exact_mut(f))
                {
                    self.backward_column(params, ggamma, gbeta, xc, dyc, dxc);
                }
            },
        )
    }

    /// One sample's backward pass (dgamma and dbeta accumulated, dx written), for a caller
    /// already inside [`simd::dispatch`]: the column loop of [`LayerNorm::backward`], so the
    /// same bits when called for the columns in order.
    #[inline(always)]
    pub(crate) fn backward_column<T: Float>(
        &self,
        params: &[T],
        ggamma: &mut [T],
        gbeta: &mut [T],
        xc: &[T],
        dyc: &[T],
        dxc: &mut [T],
    ) {
        let f = self.features;
        let gamma = &params[self.offset..self.offset + f];
        let n = T::from_f64(f as f64);
        let (mean, rstd) = self.stats(xc);
        // xhat = (x - mean) rstd; dxhat = dy gamma;
        // dx = rstd (dxhat - mean(dxhat) - xhat mean(dxhat xhat)).
        // s1 = sum(dy gamma); s2 = sum(dy gamma (x - mean)) rstd.
        // One pass: the parameter gradients and both sums (16 partial sums each).
        let (mut a1, mut a2) = ([T::zero(); 16], [T::zero(); 16]);
        let whole = f / 16 * 16;
        let (gg_main, gg_rest) = ggamma[..f].split_at_mut(whole);
        let (gb_main, gb_rest) = gbeta[..f].split_at_mut(whole);
        let lanes = dyc
            .chunks_exact(16)
            .zip(xc.chunks_exact(16))
            .zip(gamma.chunks_exact(16))
            .zip(gg_main.chunks_exact_mut(16))
            .zip(gb_main.chunks_exact_mut(16));
        for ((((d, x), g), gg), gb) in lanes {
            for l in 0..16 {
                let c = x[l] - mean;
                let dg = d[l] * g[l];
                gg[l] += d[l] * c * rstd;
                gb[l] += d[l];
                a1[l] += dg;
                a2[l] += dg * c;
            }
        }
        let (mut s1, mut s2) = (a1.iter().fold(T::zero(), |a, &v| a + v), a2.iter().fold(T::zero(), |a, &v| a + v));
        for (k, (gg, gb)) in gg_rest.iter_mut().zip(gb_rest.iter_mut()).enumerate() {
            let (d, c) = (dyc[whole + k], xc[whole + k] - mean);
            *gg += d * c * rstd;
            *gb += d;
            s1 += d * gamma[whole + k];
            s2 += d * gamma[whole + k] * c;
        }
        let (m1, m2) = (s1 / n, s2 * rstd / n);
        for (((d, &x), &dyv), &g) in dxc.iter_mut().zip(xc).zip(dyc).zip(gamma) {
            *d = rstd * (dyv * g - m1 - (x - mean) * rstd * m2);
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
            super::checkpoint::Tensor {
                name: format!("{name}.weight"),
                shape: vec![f],
                data: params[self.offset..self.offset + f].to_vec(),
            },
            super::checkpoint::Tensor {
                name: format!("{name}.bias"),
                shape: vec![f],
                data: params[self.offset + f..self.offset + 2 * f].to_vec(),
            },
        ]
    }

    pub fn load(
        &self,
        params: &mut [f32],
        tensors: &std::collections::BTreeMap<String, super::checkpoint::Tensor>,
        name: &str,
    ) {
        let f = self.features;
        params[self.offset..self.offset + f].copy_from_slice(&tensors[&format!("{name}.weight")].data);
        params[self.offset + f..self.offset + 2 * f].copy_from_slice(&tensors[&format!("{name}.bias")].data);
    }
}
