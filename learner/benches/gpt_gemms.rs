//! The matrix products of one GPT train step of `qphil bench nn` (2 layers, d 128, 4 heads,
//! vocab 64, batch 64 x context 32), each shape timed alone with faer, one thread: the floor
//! under the step when everything else is free. `benches/gpt_gemm_floor.sh` runs it beside
//! the same products in PyTorch. With `--per-shape`, also each dense shape of the first
//! layer's products, in ms and GFLOP/s.
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use std::time::Instant;
fn shapes() -> Vec<(usize, usize, usize, bool, bool, usize)> {
    let n = 2048;
    let mut v = Vec::new();
    for _ in 0..2 {
        for (o, i) in [(384, 128), (128, 128), (512, 128), (128, 512)] {
            v.push((o, i, n, false, false, 1)); // y = W x
            v.push((o, n, i, false, true, 1)); // dW = dy x^T
            v.push((i, o, n, true, false, 1)); // dx = W^T dy
        }
        // attention, per sequence and head: 2 forward, 4 backward 32x32x32 products
        v.push((32, 32, 32, true, false, 256 * 6));
    }
    v.push((64, 128, n, false, false, 1));
    v.push((64, n, 128, false, true, 1));
    v.push((128, 64, n, true, false, 1));
    v
}
fn main() {
    let per_shape = std::env::args().any(|a| a == "--per-shape");
    let (mut total, mut dense) = (0.0, 0.0);
    for (index, (m, k, n, ta, tb, count)) in shapes().into_iter().enumerate() {
        let a = Mat::<f32>::from_fn(if ta { k } else { m }, if ta { m } else { k }, |i, j| {
            ((i * 7 + j) % 13) as f32 * 0.01
        });
        let b = Mat::<f32>::from_fn(if tb { n } else { k }, if tb { k } else { n }, |i, j| {
            ((i * 3 + j) % 11) as f32 * 0.01
        });
        let mut c = Mat::<f32>::zeros(m, n);
        let reps = (3000 / count).clamp(3, 20);
        let mut best = f64::MAX;
        for _ in 0..5 {
            let s = Instant::now();
            for _ in 0..reps * count {
                let ar = if ta { a.as_ref().transpose() } else { a.as_ref() };
                let br = if tb { b.as_ref().transpose() } else { b.as_ref() };
                matmul(c.as_mut(), Accum::Replace, ar, br, 1.0, Par::Seq);
            }
            best = best.min(s.elapsed().as_secs_f64() / reps as f64);
        }
        total += best;
        if count == 1 {
            dense += best;
        }
        if per_shape && count == 1 && index < 12 {
            println!(
                "{m} x {k} x {n}{}: {:.3} ms, {:.1} GFLOP/s",
                [" (A transposed)", ""][!ta as usize].to_owned() + [" (B transposed)", ""][!tb as usize],
                best * 1e3,
                2.0 * (m * k * n) as f64 / best / 1e9
            );
        }
    }
    println!(
        "faer: the GEMMs of one GPT step take {:.1} ms ({:.1} ms without the per-head attention products)",
        total * 1e3,
        dense * 1e3
    );
}
