//! Whether a product kernel of our own could beat faer's on the GPT step's dense products
//! while giving the same bits (so RESULTS.md would stand): the twelve dense shapes of one
//! layer (`gpt_gemms --per-shape`), each in faer and in the kernel below with two block
//! sizes, timed side by side on one thread, and compared bit for bit.
//!
//! The kernel repeats faer's order of sums (private-gemm-x86, which faer 0.24 calls for f32
//! on AVX-512): the summed index in chunks of 512, each chunk one fused multiply-add per
//! term from zero, the chunks added to the output in order. It packs A (and B where B is
//! read across rows) and holds a 32 x 12 or 64 x 6 block of the output in registers, where
//! faer holds 96 x 4. Run: `taskset -c 0 cargo bench -q -p learner --bench dense_kernel --` (x86-64 with
//! AVX-512F only). Measured in BENCHMARKS.md ("A product kernel of our own").
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use std::time::Instant;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

const CHUNK: usize = 512;

/// One way to compute a shape's product into the output.
type Run<'a> = Box<dyn FnMut(&mut [f32]) + 'a>;

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        assert!(std::is_x86_feature_detected!("avx512f"), "dense_kernel needs AVX-512F");
        let n = 2048;
        let mut shapes = Vec::new();
        for (o, i) in [(384, 128), (128, 128), (512, 128), (128, 512)] {
            shapes.push((o, n, i, false, false, false)); // y = W x
            shapes.push((o, i, n, false, true, true)); // dW += dy x^T
            shapes.push((i, n, o, true, false, false)); // dx = W^T dy
        }
        let mut totals = [0.0f64; 3];
        let mut differ_total = 0;
        for (m, nn, k, ta, tb, acc) in shapes {
            let a: Vec<f32> = (0..m * k).map(|i| ((i * 7 + 3) % 13) as f32 * 0.013 - 0.07).collect();
            let b: Vec<f32> = (0..k * nn).map(|i| ((i * 3 + 1) % 11) as f32 * 0.011 - 0.05).collect();
            let c0: Vec<f32> = (0..m * nn).map(|i| (i % 5) as f32 * 0.1).collect();
            let faer_product = |c: &mut [f32]| {
                let am = if ta {
                    MatRef::from_column_major_slice(&a, k, m).transpose()
                } else {
                    MatRef::from_column_major_slice(&a, m, k)
                };
                let bm = if tb {
                    MatRef::from_column_major_slice(&b, nn, k).transpose()
                } else {
                    MatRef::from_column_major_slice(&b, k, nn)
                };
                matmul(
                    MatMut::from_column_major_slice_mut(c, m, nn),
                    if acc { Accum::Add } else { Accum::Replace },
                    am,
                    bm,
                    1.0f32,
                    Par::Seq,
                );
            };
            let (mut scratch_32x12, mut scratch_64x6) = (Vec::new(), Vec::new());
            let mut runs: [Run; 3] = [
                Box::new(faer_product),
                Box::new(|c: &mut [f32]| product::<2, 12>(c, m, nn, k, &a, ta, &b, tb, acc, &mut scratch_32x12)),
                Box::new(|c: &mut [f32]| product::<4, 6>(c, m, nn, k, &a, ta, &b, tb, acc, &mut scratch_64x6)),
            ];
            let mut outputs = vec![c0.clone(), c0.clone(), c0.clone()];
            for (run, c) in runs.iter_mut().zip(&mut outputs) {
                run(c);
            }
            let differ: usize = outputs[1..]
                .iter()
                .map(|o| o.iter().zip(&outputs[0]).filter(|(x, y)| x.to_bits() != y.to_bits()).count())
                .sum();
            differ_total += differ;
            let mut best = [f64::MAX; 3];
            for _ in 0..7 {
                for (v, (run, c)) in runs.iter_mut().zip(&mut outputs).enumerate() {
                    let s = Instant::now();
                    for _ in 0..10 {
                        run(c);
                    }
                    best[v] = best[v].min(s.elapsed().as_secs_f64() / 10.0);
                }
            }
            for v in 0..3 {
                totals[v] += best[v];
            }
            let g = |t: f64| 2.0 * (m * nn * k) as f64 / t / 1e9;
            println!(
                "{m} x {k} x {nn}{}{}: faer {:.3} ms ({:.0} GFLOP/s), 32 x 12 {:.3} ms ({:.0}), 64 x 6 {:.3} ms ({:.0}); outputs differing from faer's bits: {differ}",
                if ta { " (A transposed)" } else { "" },
                if tb { " (B transposed)" } else { "" },
                best[0] * 1e3,
                g(best[0]),
                best[1] * 1e3,
                g(best[1]),
                best[2] * 1e3,
                g(best[2])
            );
        }
        println!(
            "total: faer {:.2} ms, 32 x 12 {:.2} ms ({:.3}x faer's speed), 64 x 6 {:.2} ms ({:.3}x); {differ_total} outputs differ from faer's bits",
            totals[0] * 1e3,
            totals[1] * 1e3,
            totals[0] / totals[1],
            totals[2] * 1e3,
            totals[0] / totals[2]
        );
    }
}

/// `c [m x n]` = (or += when `acc`) A B, A `[m x k]` column-major (or the transpose of a
/// `[k x m]` one when `ta`), B `[k x n]` column-major (or the transpose of `[n x k]` when
/// `tb`); m a multiple of 16 REGS.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
fn product<const REGS: usize, const COLS: usize>(
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    acc: bool,
    scratch: &mut Vec<f32>,
) {
    let rows = 16 * REGS;
    assert!(m.is_multiple_of(rows) && c.len() >= m * n && a.len() >= m * k && b.len() >= k * n);
    let chunk = k.min(CHUNK);
    scratch.resize(m * chunk + chunk * COLS, 0.0);
    let (packed_a, packed_b) = scratch.split_at_mut(m * chunk);
    // SAFETY: AVX-512F is present (checked in main); all offsets stay inside the slices,
    // whose lengths were checked above.
    unsafe {
        let (cp, ap, bp) = (c.as_mut_ptr(), a.as_ptr(), b.as_ptr());
        for k0 in (0..k).step_by(CHUNK) {
            let kc = CHUNK.min(k - k0);
            let replace = k0 == 0 && !acc;
            pack_a::<REGS>(ap, m, k, k0, kc, ta, packed_a.as_mut_ptr());
            let mut j0 = 0;
            while j0 < n {
                let cols = COLS.min(n - j0);
                let (panel, rs, cs) = if tb {
                    pack_b_rows(bp.add(j0 + k0 * n), n, kc, cols, COLS, packed_b.as_mut_ptr());
                    (packed_b.as_ptr(), COLS, 1)
                } else {
                    (bp.add(k0 + j0 * k), 1, k)
                };
                for p in 0..m / rows {
                    let (apanel, cblock) = (packed_a.as_ptr().add(p * rows * kc), cp.add(p * rows + j0 * m));
                    if cols == COLS {
                        block::<REGS, COLS>(kc, apanel, panel, rs, cs, cblock, m, replace);
                    } else {
                        for j in 0..cols {
                            block::<REGS, 1>(kc, apanel, panel.add(j * cs), rs, cs, cblock.add(j * m), m, replace);
                        }
                    }
                }
                j0 += cols;
            }
        }
    }
}

/// Rows k0..k0 + kc of A as panels of 16 REGS rows, each `[kc x 16 REGS]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pack_a<const REGS: usize>(
    a: *const f32,
    m: usize,
    k: usize,
    k0: usize,
    kc: usize,
    transposed: bool,
    out: *mut f32,
) {
    let rows = 16 * REGS;
    if transposed {
        for i in 0..m {
            let (src, dst) = (a.add(k0 + i * k), out.add((i / rows) * rows * kc + i % rows));
            for t in 0..kc {
                *dst.add(t * rows) = *src.add(t);
            }
        }
    } else {
        for p in 0..m / rows {
            for t in 0..kc {
                for r in 0..REGS {
                    _mm512_storeu_ps(
                        out.add((p * kc + t) * rows + 16 * r),
                        _mm512_loadu_ps(a.add(p * rows + 16 * r + (k0 + t) * m)),
                    );
                }
            }
        }
    }
}

/// `cols` consecutive floats of each of `kc` rows (row r at `b + r * ld`) into `[kc x width]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pack_b_rows(b: *const f32, ld: usize, kc: usize, cols: usize, width: usize, out: *mut f32) {
    let mask = ((1u32 << cols) - 1) as __mmask16;
    for r in 0..kc {
        _mm512_mask_storeu_ps(out.add(r * width), mask, _mm512_maskz_loadu_ps(mask, b.add(r * ld)));
    }
}

/// A 16 REGS x N block of C: the sum over t < kc of packed A's row t times B[t, j] (at
/// `b + t * rs + j * cs`), one fused multiply-add per term from zero, then stored or added.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn block<const REGS: usize, const N: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    rs: usize,
    cs: usize,
    c: *mut f32,
    ldc: usize,
    replace: bool,
) {
    let rows = 16 * REGS;
    let mut acc = [[_mm512_setzero_ps(); REGS]; N];
    for t in 0..kc {
        let mut av = [_mm512_setzero_ps(); REGS];
        for (r, v) in av.iter_mut().enumerate() {
            *v = _mm512_loadu_ps(a.add(t * rows + 16 * r));
        }
        for (j, accj) in acc.iter_mut().enumerate() {
            let bj = _mm512_set1_ps(*b.add(t * rs + j * cs));
            for r in 0..REGS {
                accj[r] = _mm512_fmadd_ps(av[r], bj, accj[r]);
            }
        }
    }
    for (j, accj) in acc.iter().enumerate() {
        for (r, &v) in accj.iter().enumerate() {
            let dst = c.add(j * ldc + 16 * r);
            _mm512_storeu_ps(dst, if replace { v } else { _mm512_add_ps(_mm512_loadu_ps(dst), v) });
        }
    }
}
