//! Linear layer: `y = W x + b`, W `[out x in]` column-major and b `[out]` in the flat buffer.

use faer::linalg::matmul::matmul;
use faer::{Accum, Par};
use sim_workers::rng::Rng;

use super::{mat, mat_mut, uniform_init, Float, Params};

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
        let (w, b) = self.split(params);
        let mut ym = mat_mut(y, self.outputs, batch);
        matmul(ym.as_mut(), Accum::Replace, mat(w, self.outputs, self.inputs), mat(x, self.inputs, batch), T::one(), Par::Seq);
        for j in 0..batch {
            let col = &mut y[j * self.outputs..(j + 1) * self.outputs];
            for (v, &bi) in col.iter_mut().zip(b) {
                *v += bi;
            }
        }
    }

    /// Accumulates dW += dy x^T and db += sum(dy) into `grads`; writes dx = W^T dy when asked.
    pub fn backward<T: Float>(&self, params: &[T], grads: &mut [T], x: &[T], dy: &[T], batch: usize, dx: Option<&mut [T]>) {
        let wlen = self.inputs * self.outputs;
        let (gw, gb) = grads[self.offset..self.offset + wlen + self.outputs].split_at_mut(wlen);
        matmul(mat_mut(gw, self.outputs, self.inputs), Accum::Add, mat(dy, self.outputs, batch), mat(x, self.inputs, batch).transpose(), T::one(), Par::Seq);
        for j in 0..batch {
            for (g, &d) in gb.iter_mut().zip(&dy[j * self.outputs..(j + 1) * self.outputs]) {
                *g += d;
            }
        }
        if let Some(dx) = dx {
            let (w, _) = self.split(params);
            matmul(mat_mut(dx, self.inputs, batch), Accum::Replace, mat(w, self.outputs, self.inputs).transpose(), mat(dy, self.outputs, batch), T::one(), Par::Seq);
        }
    }
}
