//! Neural networks on faer with hand-written forward and backward passes (no autograd tape).
//!
//! Conventions:
//! - Activations are matrices `[features x batch]`, column-major: one sample per column,
//!   contiguous, so a row-major dataset batch is used as is.
//! - A model's parameters live in one flat buffer (`Params::values`), its gradients in a
//!   second of the same length; layers hold offsets into them. Optimisers work on the flat
//!   buffers.
//! - Everything is generic over `Float` (f32 for training, f64 for gradient checks).
//! - Backward passes accumulate into the gradient buffer (`+=`); `Params::zero_grad` clears it.

// Forward and backward passes take their parameters, inputs, caches and gradient buffers
// explicitly (nothing allocated behind the caller's back), hence their long argument lists.
#![allow(clippy::too_many_arguments)]

pub mod activation;
pub mod adam;
pub mod attention;
pub mod bf16;
pub mod checkpoint;
pub mod fused_attention;
pub mod gpt;
pub mod init;
pub mod int8;
pub mod layer_norm;
pub mod linear;
pub mod loss;
pub mod mlp;
pub mod products;
pub mod simd;

use std::sync::atomic::{AtomicUsize, Ordering};

use faer::{MatMut, MatRef, Par};
use qphil_data::rng::Rng;

/// The scalar types the networks run in.
pub trait Float:
    faer::traits::RealField + num_traits::Float + Copy + Default + Send + Sync + std::fmt::Debug + 'static
{
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    /// tanh: a vectorisable rational approximation for f32 (max error about 1e-7), the exact
    /// function for f64 (so that f64 gradient checks test the formulas).
    fn tanh_fast(self) -> Self;
    /// exp: a branch-free, vectorisable version for f32 (relative error about 1e-7), the exact
    /// function for f64.
    fn exp_fast(self) -> Self;
    /// `x` as f32 values where `Self` is f32 (for kernels written for f32 only), else None.
    fn as_f32(x: &[Self]) -> Option<&[f32]>;
    fn as_f32_mut(x: &mut [Self]) -> Option<&mut [f32]>;
}

impl Float for f64 {
    fn from_f64(x: f64) -> Self {
        x
    }
    fn to_f64(self) -> f64 {
        self
    }
    fn tanh_fast(self) -> Self {
        self.tanh()
    }
    fn exp_fast(self) -> Self {
        self.exp()
    }
    fn as_f32(_: &[Self]) -> Option<&[f32]> {
        None
    }
    fn as_f32_mut(_: &mut [Self]) -> Option<&mut [f32]> {
        None
    }
}

impl Float for f32 {
    fn from_f64(x: f64) -> Self {
        x as f32
    }
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn tanh_fast(self) -> Self {
        fast_tanh_f32(self)
    }
    #[inline(always)]
    fn exp_fast(self) -> Self {
        fast_exp_f32(self)
    }
    fn as_f32(x: &[Self]) -> Option<&[f32]> {
        Some(x)
    }
    fn as_f32_mut(x: &mut [Self]) -> Option<&mut [f32]> {
        Some(x)
    }
}

/// exp(x) for f32: x = n ln 2 + r with n rounded by the 1.5 * 2^23 trick (no `round` call),
/// r in [-ln2/2, ln2/2] through a two-part ln 2, e^r by its degree-6 Taylor polynomial, and
/// 2^n written into the exponent bits. Clamped to [-87, 88] (no denormals, no infinities).
#[inline(always)]
pub fn fast_exp_f32(x: f32) -> f32 {
    const SHIFT: f32 = 12_582_912.0; // 1.5 * 2^23
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + SHIFT) - SHIFT;
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// tanh(x) for f32 as a 13/6 rational function on [-7.9, 7.9] (Eigen's `ptanh` coefficients),
/// clamped outside; branch-free, so loops over it vectorise.
// The coefficients keep the digits they were fitted with; each rounds to the f32 it names.
#[allow(clippy::excessive_precision)]
#[inline(always)]
pub fn fast_tanh_f32(x: f32) -> f32 {
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let p = x2
        * (x2
            * (x2 * (x2 * (x2 * (x2 * -2.760_768_5e-16 + 2.000_187_9e-13) + -8.604_671_5e-11) + 5.122_297_3e-8)
                + 1.485_722_4e-5)
            + 6.372_619_3e-4)
        + 4.893_524_6e-3;
    let q = x2 * (x2 * (x2 * 1.198_258_4e-6 + 1.185_347_1e-4) + 2.268_434_7e-3) + 4.893_525e-3;
    (x * p) / q
}

static THREADS: AtomicUsize = AtomicUsize::new(1);

/// Matrix products of at least this many multiply-adds use the threads of [`set_threads`];
/// smaller ones stay on the calling thread (measured in BENCHMARKS.md).
pub const PARALLEL_MIN_MACS: usize = 1 << 27;

/// Threads for large matrix products (default 1: everything sequential).
pub fn set_threads(n: usize) {
    THREADS.store(n.max(1), Ordering::Relaxed);
}

pub fn threads() -> usize {
    THREADS.load(Ordering::Relaxed)
}

/// The parallelism for an `m x k` by `k x n` product.
pub fn par_for(m: usize, n: usize, k: usize) -> Par {
    let t = threads();
    if t > 1 && m.saturating_mul(n).saturating_mul(k) >= PARALLEL_MIN_MACS {
        Par::rayon(t)
    } else {
        Par::Seq
    }
}

/// Parameters and gradients of a model, flat.
#[derive(Clone, Debug, PartialEq)]
pub struct Params<T> {
    pub values: Vec<T>,
    pub grads: Vec<T>,
}

impl<T: Float> Params<T> {
    pub fn new() -> Params<T> {
        Params { values: Vec::new(), grads: Vec::new() }
    }
    /// Reserves `n` parameters and returns their offset.
    pub fn alloc(&mut self, n: usize) -> usize {
        let at = self.values.len();
        self.values.resize(at + n, T::zero());
        self.grads.resize(at + n, T::zero());
        at
    }
    pub fn len(&self) -> usize {
        self.values.len()
    }
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }
    pub fn zero_grad(&mut self) {
        self.grads.iter_mut().for_each(|g| *g = T::zero());
    }
    /// Global L2 norm of the gradients.
    pub fn grad_norm(&self) -> T {
        self.grads.iter().fold(T::zero(), |a, &g| a + g * g).sqrt()
    }
    /// Polyak averaging of a target copy: `self = tau * online + (1 - tau) * self`.
    pub fn polyak_from(&mut self, online: &Params<T>, tau: T) {
        assert_eq!(self.values.len(), online.values.len(), "target and online models differ in size");
        for (t, &o) in self.values.iter_mut().zip(&online.values) {
            *t = tau * o + (T::one() - tau) * *t;
        }
    }
}

impl<T: Float> Default for Params<T> {
    fn default() -> Self {
        Params::new()
    }
}

/// A `[rows x cols]` column-major view of `data`.
pub fn mat<T>(data: &[T], rows: usize, cols: usize) -> MatRef<'_, T> {
    MatRef::from_column_major_slice(&data[..rows * cols], rows, cols)
}

/// A mutable `[rows x cols]` column-major view of `data`.
pub fn mat_mut<T>(data: &mut [T], rows: usize, cols: usize) -> MatMut<'_, T> {
    MatMut::from_column_major_slice_mut(&mut data[..rows * cols], rows, cols)
}

/// PyTorch's default init for a linear layer: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
pub fn uniform_init<T: Float>(out: &mut [T], fan_in: usize, rng: &mut Rng) {
    let bound = 1.0 / (fan_in as f64).sqrt();
    for v in out.iter_mut() {
        *v = T::from_f64(rng.uniform(-bound, bound));
    }
}
