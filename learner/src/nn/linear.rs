//! Linear layer: `y = W x + b`, W `[out x in]` column-major and b `[out]` in the flat buffer.

use faer::linalg::matmul::matmul;
use faer::Accum;
use qphil_data::rng::Rng;

use super::products::Product;
use super::{mat, mat_mut, par_for, uniform_init, Float, Params};

#[derive(Clone, Debug, PartialEq)]
pub struct Linear {
    pub inputs: usize,
    pub outputs: usize,
    /// Offset of W (then b) in the parameter buffer.
    pub offset: usize,
}

impl Linear {
    /// Allocates and initialises (PyTorch's default) a layer in `params`.
    pub fn new<T: Float>(params: &mut Params<T>, inputs: usize, outputs: usize, rng: &mut Rng) -> Linear {
        let offset = params.alloc(inputs * outputs + outputs);
        uniform_init(&mut params.values[offset..offset + inputs * outputs + outputs], inputs, rng);
        Linear { inputs, outputs, offset }
    }

    pub fn num_params(&self) -> usize {
        self.inputs * self.outputs + self.outputs
    }

    fn split<'a, T>(&self, v: &'a [T]) -> (&'a [T], &'a [T]) {
        let w = self.inputs * self.outputs;
        (&v[self.offset..self.offset + w], &v[self.offset + w..self.offset + w + self.outputs])
    }

    /// `y [out x batch] = W x [in x batch] + b`.
    pub fn forward<T: Float>(&self, params: &[T], x: &[T], batch: usize, y: &mut [T]) {
        self.forward_without_bias(params, x, batch, y);
        let b = self.bias(params);
        super::simd::dispatch(
            #[inline(always)]
            || {
                for col in y[..batch * self.outputs].chunks_exact_mut(self.outputs) {
                    for (v, &bi) in col.iter_mut().zip(b) {
                        *v += bi;
                    }
                }
            },
        );
    }

    /// `y = W x` alone, for a caller that adds the bias in a pass of its own (the same bits
    /// as `forward` once it has).
    pub fn forward_without_bias<T: Float>(&self, params: &[T], x: &[T], batch: usize, y: &mut [T]) {
        let (w, _) = self.split(params);
        let (m, n, k) = (self.outputs, batch, self.inputs);
        super::products::note(Product { m, n, k, a_transposed: false, b_transposed: false, accumulate: false });
        matmul(
            mat_mut(y, self.outputs, batch),
            Accum::Replace,
            mat(w, self.outputs, self.inputs),
            mat(x, self.inputs, batch),
            T::one(),
            par_for(self.outputs, batch, self.inputs),
        );
    }

    /// The bias b `[out]`.
    pub fn bias<'a, T>(&self, params: &'a [T]) -> &'a [T] {
        self.split(params).1
    }

    /// Accumulates dW += dy x^T and db += sum(dy) into `grads`; writes dx = W^T dy when asked.
    pub fn backward<T: Float>(
        &self,
        params: &[T],
        grads: &mut [T],
        x: &[T],
        dy: &[T],
        batch: usize,
        dx: Option<&mut [T]>,
    ) {
        let gb = self.bias_grad_mut(grads);
        super::simd::dispatch(
            #[inline(always)]
            || {
                for col in dy[..batch * self.outputs].chunks_exact(self.outputs) {
                    for (g, &d) in gb.iter_mut().zip(col) {
                        *g += d;
                    }
                }
            },
        );
        self.weight_backward(params, grads, x, dy, batch, dx);
    }

    /// [`Linear::backward`] without db, for a caller that accumulated it in a pass of its
    /// own (column by column, in order: the same bits).
    pub fn weight_backward<T: Float>(
        &self,
        params: &[T],
        grads: &mut [T],
        x: &[T],
        dy: &[T],
        batch: usize,
        dx: Option<&mut [T]>,
    ) {
        let wlen = self.inputs * self.outputs;
        let gw = &mut grads[self.offset..self.offset + wlen];
        let (m, n, k) = (self.outputs, self.inputs, batch);
        super::products::note(Product { m, n, k, a_transposed: false, b_transposed: true, accumulate: true });
        matmul(
            mat_mut(gw, self.outputs, self.inputs),
            Accum::Add,
            mat(dy, self.outputs, batch),
            mat(x, self.inputs, batch).transpose(),
            T::one(),
            par_for(self.outputs, self.inputs, batch),
        );
        if let Some(dx) = dx {
            self.input_gradient(params, dy, batch, 0..self.inputs, dx);
        }
    }

    /// db `[out]`, the bias's slice of the gradient buffer.
    pub fn bias_grad_mut<'a, T>(&self, grads: &'a mut [T]) -> &'a mut [T] {
        let w = self.inputs * self.outputs;
        &mut grads[self.offset + w..self.offset + w + self.outputs]
    }
}

impl Linear {
    /// Writes `dx [inputs.len() x batch] = W[:, inputs]^T dy` alone: the input gradient of
    /// some of the inputs, with no parameter gradient (the same bits as those rows of
    /// [`Linear::backward`]'s dx).
    pub fn input_gradient<T: Float>(
        &self,
        params: &[T],
        dy: &[T],
        batch: usize,
        inputs: std::ops::Range<usize>,
        dx: &mut [T],
    ) {
        assert!(inputs.end <= self.inputs, "input rows {inputs:?} of a {}-input layer", self.inputs);
        let (w, _) = self.split(params);
        let (m, n, k) = (inputs.len(), batch, self.outputs);
        super::products::note(Product { m, n, k, a_transposed: true, b_transposed: false, accumulate: false });
        matmul(
            mat_mut(dx, m, batch),
            Accum::Replace,
            mat(w, self.outputs, self.inputs).subcols(inputs.start, m).transpose(),
            mat(dy, self.outputs, batch),
            T::one(),
            par_for(m, batch, self.outputs),
        );
    }
}

/// Checkpoint layout, PyTorch's: `NAME.weight` [out, in] row-major (the transpose of the
/// flat buffer's column-major W) and `NAME.bias` [out].
impl Linear {
    pub fn tensor_shapes(&self, name: &str) -> Vec<(String, Vec<usize>)> {
        vec![(format!("{name}.weight"), vec![self.outputs, self.inputs]), (format!("{name}.bias"), vec![self.outputs])]
    }

    pub fn tensors(&self, params: &[f32], name: &str) -> Vec<super::checkpoint::Tensor> {
        let w = &params[self.offset..self.offset + self.inputs * self.outputs];
        let weight = (0..self.outputs).flat_map(|o| (0..self.inputs).map(move |i| w[i * self.outputs + o])).collect();
        let bias = params[self.offset + self.inputs * self.outputs..self.offset + self.num_params()].to_vec();
        let [ws, bs] = [vec![self.outputs, self.inputs], vec![self.outputs]];
        vec![
            super::checkpoint::Tensor { name: format!("{name}.weight"), shape: ws, data: weight },
            super::checkpoint::Tensor { name: format!("{name}.bias"), shape: bs, data: bias },
        ]
    }

    /// Loads tensors already checked by `checkpoint::expect_tensors`.
    pub fn load(
        &self,
        params: &mut [f32],
        tensors: &std::collections::BTreeMap<String, super::checkpoint::Tensor>,
        name: &str,
    ) {
        let w = &tensors[&format!("{name}.weight")].data;
        for o in 0..self.outputs {
            for i in 0..self.inputs {
                params[self.offset + i * self.outputs + o] = w[o * self.inputs + i];
            }
        }
        params[self.offset + self.inputs * self.outputs..self.offset + self.num_params()]
            .copy_from_slice(&tensors[&format!("{name}.bias")].data);
    }
}
