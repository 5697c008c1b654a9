//! The per-sequence, per-head work of causal self-attention in f32 on AVX-512, written for
//! its shape (a head width that is a multiple of 16, a few dozen positions): the products,
//! with the masked half skipped and the operands read where they lie in the strided q/k/v
//! buffer (faer's general product packs 32-float slivers), and the softmax and its backward
//! pass with masked 16-lane loads and stores instead of scalar tails.
//!
//! Every output is the same sum that faer's kernels and the generic loops of `attention.rs`
//! compute, in the same order: for the products one fused multiply-add per term, in order
//! of the summed index, from zero, then the scale (the terms skipped are products with the
//! causal zeros of the weights, which add nothing); for the softmax sums `simd::sum`'s and
//! `simd::dot`'s 16 partial sums and tails. So the two paths give the same bits, which
//! `fused_attention_matches_faer_bit_for_bit` (learner/tests/sequence.rs) checks against
//! the faer version in Cargo.lock, and the f64 gradient checks of the faer path cover this one.
//!
//! Layouts (column-major, as in `attention.rs`): a head's q, k, v, dO are `[dh x len]` blocks
//! with column stride `ld`; weights and scores are `[len x len]`, column t holding query t's
//! row over keys s.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Lanes per register.
pub const LANES: usize = 16;
/// Columns per block: eight independent accumulators keep both FMA units busy through the
/// 4-cycle latency.
const BLOCK: usize = 8;

/// Whether the loops run here: x86-64 with AVX-512F, and a head width they are written for.
pub fn available(dh: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        dh.is_multiple_of(LANES) && dh > 0 && std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = dh;
        false
    }
}

fn check(dh: usize) {
    assert!(available(dh), "fused attention needs AVX-512F and a head width that is a multiple of {LANES} (got {dh})");
}

/// `xt[j * lp + s] = x[s * ld + j]` for j < dh, s < len: the transpose of a head's block,
/// each row padded with zeros to `lp` (`padded(len)`).
pub fn pack_transposed(x: &[f32], ld: usize, dh: usize, len: usize, xt: &mut [f32]) {
    check(dh);
    let lp = padded(len);
    assert!(len > 0 && x.len() >= (len - 1) * ld + dh && xt.len() >= dh * lp, "pack: block out of range");
    #[cfg(target_arch = "x86_64")]
    for s0 in (0..lp).step_by(LANES) {
        for j0 in (0..dh).step_by(LANES) {
            // SAFETY: AVX-512F is present (check); the tile reads columns s0.. of x that
            // exist (fewer than 16 at the end) and writes 16 rows of xt, all in range
            // (asserted).
            unsafe {
                transpose_tile(
                    x.as_ptr().add(s0 * ld + j0),
                    ld,
                    (len - s0).min(LANES),
                    xt.as_mut_ptr().add(j0 * lp + s0),
                    lp,
                )
            };
        }
    }
}

/// Writes the transpose of a 16 x 16 tile: row j of the output (at `xt + j * lp`) holds lane
/// j of the tile's columns `x + c * ld`, c < `cols`; columns past `cols` read as zeros.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transpose_tile(x: *const f32, ld: usize, cols: usize, xt: *mut f32, lp: usize) {
    let mut r = [_mm512_setzero_ps(); LANES];
    for (c, v) in r.iter_mut().enumerate().take(cols) {
        *v = _mm512_loadu_ps(x.add(c * ld));
    }
    // u[4g + k], 128-bit lane L: element 4L + k of columns 4g..4g + 4.
    let mut u = [_mm512_setzero_ps(); LANES];
    for g in 0..4 {
        let (a, b, c, d) = (r[4 * g], r[4 * g + 1], r[4 * g + 2], r[4 * g + 3]);
        let (lo_ab, hi_ab) = (_mm512_castps_pd(_mm512_unpacklo_ps(a, b)), _mm512_castps_pd(_mm512_unpackhi_ps(a, b)));
        let (lo_cd, hi_cd) = (_mm512_castps_pd(_mm512_unpacklo_ps(c, d)), _mm512_castps_pd(_mm512_unpackhi_ps(c, d)));
        u[4 * g] = _mm512_castpd_ps(_mm512_unpacklo_pd(lo_ab, lo_cd));
        u[4 * g + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(lo_ab, lo_cd));
        u[4 * g + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(hi_ab, hi_cd));
        u[4 * g + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(hi_ab, hi_cd));
    }
    // Gather the four 128-bit lanes of each element: element 4L + k from u[k], u[4 + k],
    // u[8 + k], u[12 + k], lane L of each.
    for k in 0..4 {
        let (a_even, a_odd) =
            (_mm512_shuffle_f32x4::<0x88>(u[k], u[4 + k]), _mm512_shuffle_f32x4::<0xdd>(u[k], u[4 + k]));
        let (b_even, b_odd) =
            (_mm512_shuffle_f32x4::<0x88>(u[8 + k], u[12 + k]), _mm512_shuffle_f32x4::<0xdd>(u[8 + k], u[12 + k]));
        _mm512_storeu_ps(xt.add(k * lp), _mm512_shuffle_f32x4::<0x88>(a_even, b_even));
        _mm512_storeu_ps(xt.add((8 + k) * lp), _mm512_shuffle_f32x4::<0xdd>(a_even, b_even));
        _mm512_storeu_ps(xt.add((4 + k) * lp), _mm512_shuffle_f32x4::<0x88>(a_odd, b_odd));
        _mm512_storeu_ps(xt.add((12 + k) * lp), _mm512_shuffle_f32x4::<0xdd>(a_odd, b_odd));
    }
}

/// `len` rounded up to whole registers.
pub fn padded(len: usize) -> usize {
    len.div_ceil(LANES) * LANES
}

/// Causal scores: `out[t * len + s] = alpha * sum_j xt[j * lp + s] * y[t * ld + j]` for each
/// query t and every 16-key chunk that holds a key s <= t. Entries past t in a column are
/// left for the caller to overwrite (the softmax zeroes them). `xt` is a packed transpose.
pub fn scores(xt: &[f32], y: &[f32], ld: usize, dh: usize, len: usize, alpha: f32, out: &mut [f32]) {
    check(dh);
    let lp = padded(len);
    assert!(
        len > 0 && xt.len() >= dh * lp && y.len() >= (len - 1) * ld + dh && out.len() >= len * len,
        "scores: operands out of range"
    );
    #[cfg(target_arch = "x86_64")]
    {
        let mut t0 = 0;
        while t0 + BLOCK <= len {
            // SAFETY: AVX-512F is present (check) and every index is in range (asserted).
            unsafe { scores_block::<BLOCK>(xt.as_ptr(), lp, y.as_ptr(), ld, dh, len, alpha, t0, out.as_mut_ptr()) };
            t0 += BLOCK;
        }
        for t in t0..len {
            // SAFETY: as above.
            unsafe { scores_block::<1>(xt.as_ptr(), lp, y.as_ptr(), ld, dh, len, alpha, t, out.as_mut_ptr()) };
        }
    }
}

/// Queries t0..t0 + N of `scores`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn scores_block<const N: usize>(
    xt: *const f32,
    lp: usize,
    y: *const f32,
    ld: usize,
    dh: usize,
    len: usize,
    alpha: f32,
    t0: usize,
    out: *mut f32,
) {
    let chunks = (t0 + N - 1) / LANES + 1;
    let scale = _mm512_set1_ps(alpha);
    for c in 0..chunks {
        let mut acc = [_mm512_setzero_ps(); N];
        for j in 0..dh {
            let row = _mm512_loadu_ps(xt.add(j * lp + c * LANES));
            for (i, a) in acc.iter_mut().enumerate() {
                *a = _mm512_fmadd_ps(row, _mm512_set1_ps(*y.add((t0 + i) * ld + j)), *a);
            }
        }
        let mask = first_lanes(len - c * LANES);
        for (i, a) in acc.iter().enumerate() {
            _mm512_mask_storeu_ps(out.add((t0 + i) * len + c * LANES), mask, _mm512_mul_ps(*a, scale));
        }
    }
}

/// `out[t * ld_out + j] = sum_{s <= t} x[s * ld + j] * w[t * len + s]`: each query's mix of
/// the columns of x by its weights, which must be zero past t in each column.
pub fn mix(x: &[f32], ld: usize, w: &[f32], dh: usize, len: usize, out: &mut [f32], ld_out: usize) {
    check(dh);
    assert!(
        len > 0 && x.len() >= (len - 1) * ld + dh && w.len() >= len * len && out.len() >= (len - 1) * ld_out + dh,
        "mix: operands out of range"
    );
    #[cfg(target_arch = "x86_64")]
    for jc in (0..dh).step_by(LANES) {
        let mut t0 = 0;
        while t0 + BLOCK <= len {
            // SAFETY: AVX-512F is present (check) and every index is in range (asserted).
            unsafe {
                mix_block::<BLOCK>(x.as_ptr().add(jc), ld, w.as_ptr(), len, t0, out.as_mut_ptr().add(jc), ld_out)
            };
            t0 += BLOCK;
        }
        for t in t0..len {
            // SAFETY: as above.
            unsafe { mix_block::<1>(x.as_ptr().add(jc), ld, w.as_ptr(), len, t, out.as_mut_ptr().add(jc), ld_out) };
        }
    }
}

/// Queries t0..t0 + N, 16 rows of `mix`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn mix_block<const N: usize>(
    x: *const f32,
    ld: usize,
    w: *const f32,
    len: usize,
    t0: usize,
    out: *mut f32,
    ld_out: usize,
) {
    let mut acc = [_mm512_setzero_ps(); N];
    for s in 0..t0 + N {
        let xv = _mm512_loadu_ps(x.add(s * ld));
        for (i, a) in acc.iter_mut().enumerate() {
            *a = _mm512_fmadd_ps(xv, _mm512_set1_ps(*w.add((t0 + i) * len + s)), *a);
        }
    }
    for (i, a) in acc.iter().enumerate() {
        _mm512_storeu_ps(out.add((t0 + i) * ld_out), *a);
    }
}

/// `out[s * ld_out + j] = sum_{t >= s} x[t * ld + j] * w[t * len + s]`: the mix by the
/// transposed weights (the gradients of values and keys), which must be zero past t in each
/// column.
pub fn mix_transposed(x: &[f32], ld: usize, w: &[f32], dh: usize, len: usize, out: &mut [f32], ld_out: usize) {
    check(dh);
    assert!(
        len > 0 && x.len() >= (len - 1) * ld + dh && w.len() >= len * len && out.len() >= (len - 1) * ld_out + dh,
        "mix: operands out of range"
    );
    #[cfg(target_arch = "x86_64")]
    for jc in (0..dh).step_by(LANES) {
        let mut s0 = 0;
        while s0 + BLOCK <= len {
            // SAFETY: AVX-512F is present (check) and every index is in range (asserted).
            unsafe {
                mix_transposed_block::<BLOCK>(
                    x.as_ptr().add(jc),
                    ld,
                    w.as_ptr(),
                    len,
                    s0,
                    out.as_mut_ptr().add(jc),
                    ld_out,
                )
            };
            s0 += BLOCK;
        }
        for s in s0..len {
            // SAFETY: as above.
            unsafe {
                mix_transposed_block::<1>(x.as_ptr().add(jc), ld, w.as_ptr(), len, s, out.as_mut_ptr().add(jc), ld_out)
            };
        }
    }
}

/// Keys s0..s0 + N, 16 rows of `mix_transposed`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn mix_transposed_block<const N: usize>(
    x: *const f32,
    ld: usize,
    w: *const f32,
    len: usize,
    s0: usize,
    out: *mut f32,
    ld_out: usize,
) {
    let mut acc = [_mm512_setzero_ps(); N];
    for t in s0..len {
        let xv = _mm512_loadu_ps(x.add(t * ld));
        let wt = w.add(t * len + s0);
        for (i, a) in acc.iter_mut().enumerate() {
            *a = _mm512_fmadd_ps(xv, _mm512_set1_ps(*wt.add(i)), *a);
        }
    }
    for (i, a) in acc.iter().enumerate() {
        _mm512_storeu_ps(out.add((s0 + i) * ld_out), *a);
    }
}

/// `simd::sum` of `v` (16 interleaved partial sums over whole chunks, folded in lane order,
/// plus the rest added in order), from the lanes of whole chunks already summed in `acc`
/// and the `rest` values; the same additions in the same order, so the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fold_like_simd_sum(acc: __m512, rest: &[f32]) -> f32 {
    fold_lanes(acc) + rest.iter().fold(0.0f32, |a, &v| a + v)
}

/// The 16 lanes of `acc` added in lane order from zero (`simd`'s fold of its partial sums).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fold_lanes(acc: __m512) -> f32 {
    let mut lanes = [0.0f32; LANES];
    _mm512_storeu_ps(lanes.as_mut_ptr(), acc);
    lanes.iter().fold(0.0f32, |s, &l| s + l)
}

/// `super::fast_exp_f32` on 16 lanes, operation for operation (so the same bits).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn exp_lanes(x: __m512) -> __m512 {
    let c = _mm512_set1_ps;
    let shift = c(12_582_912.0);
    let x = _mm512_min_ps(_mm512_max_ps(x, c(-87.0)), c(88.0));
    let n = _mm512_sub_ps(_mm512_add_ps(_mm512_mul_ps(x, c(std::f32::consts::LOG2_E)), shift), shift);
    let r = _mm512_sub_ps(_mm512_sub_ps(x, _mm512_mul_ps(n, c(0.693_145_75))), _mm512_mul_ps(n, c(1.428_606_8e-6)));
    let mut p = _mm512_add_ps(c(1.0 / 120.0), _mm512_mul_ps(r, c(1.0 / 720.0)));
    for k in [1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm512_add_ps(c(k), _mm512_mul_ps(r, p));
    }
    let bits = _mm512_slli_epi32::<23>(_mm512_add_epi32(_mm512_cvttps_epi32(n), _mm512_set1_epi32(127)));
    _mm512_mul_ps(p, _mm512_castsi512_ps(bits))
}

/// The mask of the first `n` lanes (all of them for n >= 16).
fn first_lanes(n: usize) -> u16 {
    if n >= LANES {
        !0
    } else {
        (1u16 << n) - 1
    }
}

/// The causal softmax of `attention.rs` (`causal_softmax_columns`) with the same bits: each
/// column t of `st` [len x len] becomes the softmax of its rows 0..=t (max-shifted, the fast
/// exp, divided by the sum), rows past t become 0.
pub fn softmax_columns(st: &mut [f32], len: usize) {
    assert!(st.len() >= len * len, "softmax: scores out of range");
    assert!(available(LANES), "fused softmax needs AVX-512F");
    #[cfg(target_arch = "x86_64")]
    {
        for t in 0..len {
            // SAFETY: AVX-512F is present (asserted) and the column is in range.
            unsafe { softmax_column(&mut st[t * len..(t + 1) * len], t + 1) };
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn softmax_column(col: &mut [f32], n: usize) {
    let p = col.as_mut_ptr();
    let whole = n / LANES * LANES;
    let mut max = _mm512_set1_ps(f32::NEG_INFINITY);
    for c in (0..n).step_by(LANES) {
        let m = first_lanes(n - c);
        max = _mm512_mask_max_ps(max, m, max, _mm512_maskz_loadu_ps(m, p.add(c)));
    }
    let max = _mm512_set1_ps(_mm512_reduce_max_ps(max));
    let mut acc = _mm512_setzero_ps();
    for c in (0..n).step_by(LANES) {
        let m = first_lanes(n - c);
        let e = exp_lanes(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, p.add(c)), max));
        _mm512_mask_storeu_ps(p.add(c), m, e);
        if c < whole {
            acc = _mm512_add_ps(acc, e);
        }
    }
    let inv = _mm512_set1_ps(1.0 / fold_like_simd_sum(acc, &col[whole..n]));
    for c in (0..col.len()).step_by(LANES) {
        let m = first_lanes(col.len() - c);
        let keep = first_lanes(n.saturating_sub(c));
        // Rows past t: the zeros of the causal mask.
        let v = _mm512_maskz_mul_ps(keep, _mm512_maskz_loadu_ps(keep, p.add(c)), inv);
        _mm512_mask_storeu_ps(p.add(c), m, v);
    }
}

/// The softmax backward of `attention.rs` with the same bits: for each column t, with p the
/// weights and ds holding dP on entry, `ds = p (ds - sum_{s <= t} p ds) scale` on rows
/// 0..=t and 0 past t.
pub fn softmax_backward_columns(p: &[f32], ds: &mut [f32], len: usize, scale: f32) {
    assert!(p.len() >= len * len && ds.len() >= len * len, "softmax backward: operands out of range");
    assert!(available(LANES), "fused softmax needs AVX-512F");
    #[cfg(target_arch = "x86_64")]
    {
        for t in 0..len {
            // SAFETY: AVX-512F is present (asserted) and the columns are in range.
            unsafe {
                softmax_backward_column(&p[t * len..(t + 1) * len], &mut ds[t * len..(t + 1) * len], t + 1, scale)
            };
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn softmax_backward_column(pc: &[f32], dc: &mut [f32], n: usize, scale: f32) {
    let (pp, dp) = (pc.as_ptr(), dc.as_mut_ptr());
    let whole = n / LANES * LANES;
    // simd::dot: 16 partial sums of products over whole chunks, then the rest in order.
    let mut acc = _mm512_setzero_ps();
    for c in (0..whole).step_by(LANES) {
        acc = _mm512_add_ps(acc, _mm512_mul_ps(_mm512_loadu_ps(pp.add(c)), _mm512_loadu_ps(dp.add(c))));
    }
    let dot = fold_lanes(acc) + pc[whole..n].iter().zip(&dc[whole..n]).fold(0.0f32, |a, (&x, &y)| a + x * y);
    let (dot, scale) = (_mm512_set1_ps(dot), _mm512_set1_ps(scale));
    for c in (0..dc.len()).step_by(LANES) {
        let m = first_lanes(dc.len() - c);
        let keep = first_lanes(n.saturating_sub(c));
        let g = _mm512_mul_ps(
            _mm512_mul_ps(
                _mm512_maskz_loadu_ps(keep, pp.add(c)),
                _mm512_sub_ps(_mm512_maskz_loadu_ps(keep, dp.add(c)), dot),
            ),
            scale,
        );
        _mm512_mask_storeu_ps(dp.add(c), m, _mm512_maskz_mov_ps(keep, g));
    }
}
