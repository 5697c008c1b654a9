//! The matrix products of the MLP layers, counted and recorded on request: what
//! `qphil bench agents` reports as an update's FLOPs, and replays alone as its floor (the
//! time the same products take with nothing else around them).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use faer::linalg::matmul::matmul;
use faer::{Accum, Par};

use super::{mat, mat_mut};

/// One product `C [m x n] (+)= op(A) op(B)` with `k` the inner size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Product {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    /// op(A) = A^T (A stored `k x m`).
    pub a_transposed: bool,
    /// op(B) = B^T (B stored `n x k`).
    pub b_transposed: bool,
    /// C += (else C =).
    pub accumulate: bool,
}

impl Product {
    /// Multiply-adds counted as two FLOPs each.
    pub fn flops(&self) -> f64 {
        2.0 * (self.m * self.n * self.k) as f64
    }
}

static RECORDING: AtomicBool = AtomicBool::new(false);
static LOG: Mutex<Vec<Product>> = Mutex::new(Vec::new());

/// Notes a product (a no-op unless [`record`] runs).
#[inline]
pub fn note(p: Product) {
    if RECORDING.load(Ordering::Relaxed) {
        LOG.lock().expect("products log").push(p);
    }
}

/// Runs `f` and returns the products it made (one recording at a time, process-wide).
pub fn record<R>(f: impl FnOnce() -> R) -> (R, Vec<Product>) {
    LOG.lock().expect("products log").clear();
    RECORDING.store(true, Ordering::Relaxed);
    let r = f();
    RECORDING.store(false, Ordering::Relaxed);
    (r, std::mem::take(&mut *LOG.lock().expect("products log")))
}

/// Seconds per pass of `products` alone, on one thread: the median of `reps` timed blocks of
/// `passes` passes over freshly allocated operands (allocated once, outside the timing), laid
/// out as the layers lay theirs out: contiguous column-major slices with no padding (a
/// padded 1-row operand takes faer's slower strided path, which the layers never do).
pub fn replay(products: &[Product], reps: usize, passes: usize) -> f64 {
    let fill = |len: usize, salt: usize| -> Vec<f32> { (0..len).map(|i| ((i + salt) % 7) as f32 * 0.1).collect() };
    let mut operands: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> =
        products.iter().map(|p| (fill(p.m * p.k, 0), fill(p.k * p.n, 3), vec![0.0; p.m * p.n])).collect();
    let mut pass = || {
        for (p, (a, b, c)) in products.iter().zip(operands.iter_mut()) {
            let accum = if p.accumulate { Accum::Add } else { Accum::Replace };
            // op(A) [m x k]: A stored m x k, or k x m when transposed; the same for B.
            let a = if p.a_transposed { mat(a, p.k, p.m).transpose() } else { mat(a, p.m, p.k) };
            let b = if p.b_transposed { mat(b, p.n, p.k).transpose() } else { mat(b, p.k, p.n) };
            matmul(mat_mut(c, p.m, p.n), accum, a, b, 1.0, Par::Seq);
        }
    };
    pass();
    let mut times: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t = Instant::now();
            for _ in 0..passes.max(1) {
                pass();
            }
            t.elapsed().as_secs_f64() / passes.max(1) as f64
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}
