//! Runtime dispatch to the widest vector instructions the CPU has, for the element-wise and
//! reduction loops of the layers (faer's matrix products dispatch on their own).
//!
//! The binary is built for baseline x86-64 (SSE2); [`dispatch`] runs a closure inside a
//! function compiled with AVX-512 or AVX2 + FMA when the CPU has them, so the loops the
//! closure inlines are vectorised 16 or 8 lanes wide. The same machine always takes the same
//! path, so results stay bit-for-bit reproducible there.
//!
//! Reductions ([`sum`], [`sum_sq_dev`], [`dot`]) keep 16 partial sums, so they vectorise (a
//! single running sum is a serial chain of additions the compiler may not reorder).

use super::Float;

/// Runs `f` with the best available instruction set (see the module comment).
#[inline(always)]
pub fn dispatch<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F (checked above).
            return unsafe { with_avx512(f) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            return unsafe { with_avx2(f) };
        }
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn with_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

const LANES: usize = 16;

#[inline(always)]
fn fold_lanes<T: Float>(acc: [T; LANES]) -> T {
    let mut s = T::zero();
    for a in acc {
        s += a;
    }
    s
}

/// Sum of `x`, in 16 interleaved partial sums.
#[inline(always)]
pub fn sum<T: Float>(x: &[T]) -> T {
    let mut acc = [T::zero(); LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..LANES {
            acc[l] += c[l];
        }
    }
    fold_lanes(acc) + rest.iter().fold(T::zero(), |a, &v| a + v)
}

/// Largest value of `x` (negative infinity when empty), in 16 interleaved maxima.
#[inline(always)]
pub fn max<T: Float>(x: &[T]) -> T {
    let mut acc = [T::neg_infinity(); LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..LANES {
            acc[l] = if c[l] > acc[l] { c[l] } else { acc[l] };
        }
    }
    acc.iter().chain(rest).fold(T::neg_infinity(), |m, &v| if v > m { v } else { m })
}

/// Sum of `(x - m)^2`.
#[inline(always)]
pub fn sum_sq_dev<T: Float>(x: &[T], m: T) -> T {
    let mut acc = [T::zero(); LANES];
    let chunks = x.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..LANES {
            let d = c[l] - m;
            acc[l] += d * d;
        }
    }
    fold_lanes(acc) + rest.iter().fold(T::zero(), |a, &v| a + (v - m) * (v - m))
}

/// Sum of `a[i] * b[i]`.
#[inline(always)]
pub fn dot<T: Float>(a: &[T], b: &[T]) -> T {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [T::zero(); LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    fold_lanes(acc) + ra.iter().zip(rb).fold(T::zero(), |s, (&x, &y)| s + x * y)
}

#[cfg(test)]
mod tests {
    #[test]
    fn reductions_match_plain_sums() {
        let x: Vec<f64> = (0..37).map(|i| (i as f64 * 0.37).sin()).collect();
        let y: Vec<f64> = (0..37).map(|i| (i as f64 * 0.11).cos()).collect();
        let plain: f64 = x.iter().sum();
        assert!((super::sum(&x) - plain).abs() < 1e-12);
        let m = plain / 37.0;
        let sq: f64 = x.iter().map(|v| (v - m) * (v - m)).sum();
        assert!((super::sum_sq_dev(&x, m) - sq).abs() < 1e-12);
        let d: f64 = x.iter().zip(&y).map(|(a, b)| a * b).sum();
        assert!((super::dot(&x, &y) - d).abs() < 1e-12);
        assert_eq!(super::dispatch(|| super::sum(&x[..16])), super::sum(&x[..16]));
    }
}
