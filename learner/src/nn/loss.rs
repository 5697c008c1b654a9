//! Losses: value and gradient with respect to the prediction.

use super::Float;

/// Mean squared error over all elements (PyTorch's `MSELoss(reduction="mean")`); writes
/// dL/dpred into `grad`.
pub fn mse<T: Float>(pred: &[T], target: &[T], grad: &mut [T]) -> T {
    assert_eq!(pred.len(), target.len(), "prediction and target sizes differ");
    let n = T::from_f64(pred.len() as f64);
    let mut loss = T::zero();
    for ((&p, &t), g) in pred.iter().zip(target).zip(grad.iter_mut()) {
        let d = p - t;
        loss += d * d;
        *g = T::from_f64(2.0) * d / n;
    }
    loss / n
}

/// Softmax cross-entropy, mean over the batch. `logits` [classes x batch] (column-major),
/// `targets[b]` the class of column b. Writes dL/dlogits into `grad`.
pub fn cross_entropy<T: Float>(logits: &[T], classes: usize, targets: &[usize], grad: &mut [T]) -> T {
    let batch = targets.len();
    assert_eq!(logits.len(), classes * batch, "logits: expected {classes} x {batch} values");
    let inv_b = T::one() / T::from_f64(batch as f64);
    if let Some(&t) = targets.iter().find(|&&t| t >= classes) {
        panic!("target class {t} out of range ({classes} classes)");
    }
    let mut loss = T::zero();
    super::simd::dispatch(
        #[inline(always)]
        || {
            for (b, &t) in targets.iter().enumerate() {
                let col = &logits[b * classes..(b + 1) * classes];
                let g = &mut grad[b * classes..(b + 1) * classes];
                let max = super::simd::max(col);
                for (gi, &v) in g.iter_mut().zip(col) {
                    *gi = (v - max).exp_fast();
                }
                let sum = super::simd::sum(g);
                loss += sum.ln() + max - col[t];
                let scale = inv_b / sum;
                for gi in g.iter_mut() {
                    *gi *= scale;
                }
                g[t] -= inv_b;
            }
        },
    );
    loss * inv_b
}

/// IQL's expectile loss, mean over elements: |tau - 1(side < 0)| u^2 with u = target - pred,
/// the side of each element given by `side` (HIQL's value loss: the target ensemble's
/// advantage) or, with `None`, by u itself. Writes dL/dpred into `grad`.
pub fn expectile<T: Float>(pred: &[T], target: &[T], tau: f64, side: Option<&[T]>, grad: &mut [T]) -> T {
    assert_eq!(pred.len(), target.len(), "prediction and target sizes differ");
    if let Some(s) = side {
        assert_eq!(s.len(), pred.len(), "side and prediction sizes differ");
    }
    let n = T::from_f64(pred.len() as f64);
    let (tau, two) = (T::from_f64(tau), T::from_f64(2.0));
    let mut loss = T::zero();
    for (i, ((&p, &t), g)) in pred.iter().zip(target).zip(grad.iter_mut()).enumerate() {
        let u = t - p;
        let below = side.map_or(u, |s| s[i]) < T::zero();
        let w = if below { T::one() - tau } else { tau };
        loss += w * u * u;
        *g = -two * w * u / n;
    }
    loss / n
}

/// Log-likelihood of `actions` under N(mean, exp(log_std)^2) per dimension (a state-independent
/// std: `log_std` [dims]; pass a fixed vector for a fixed std). Returns the mean over the
/// batch of `-weight_b * log p_b` (weights 1 for plain likelihood; AWR passes its weights) and
/// writes its gradients with respect to the mean [dims x batch] and to `log_std`.
pub fn weighted_gaussian_nll<T: Float>(
    mean: &[T],
    log_std: &[T],
    actions: &[T],
    weights: &[T],
    grad_mean: &mut [T],
    grad_log_std: &mut [T],
) -> T {
    let dims = log_std.len();
    let batch = weights.len();
    assert_eq!(mean.len(), dims * batch, "mean: expected {dims} x {batch} values");
    assert_eq!(actions.len(), dims * batch, "actions: expected {dims} x {batch} values");
    let inv_b = T::one() / T::from_f64(batch as f64);
    let half_log_2pi = T::from_f64(0.5 * (2.0 * std::f64::consts::PI).ln());
    grad_log_std.iter_mut().for_each(|g| *g = T::zero());
    let mut loss = T::zero();
    for b in 0..batch {
        let w = weights[b];
        let mut logp = T::zero();
        for d in 0..dims {
            let inv_var = (-(log_std[d] + log_std[d])).exp();
            let z = actions[b * dims + d] - mean[b * dims + d];
            logp += -T::from_f64(0.5) * z * z * inv_var - log_std[d] - half_log_2pi;
            // d(-w logp)/dmean = -w z / var; d(-w logp)/dlog_std = -w (z^2 / var - 1).
            grad_mean[b * dims + d] = -w * z * inv_var * inv_b;
            grad_log_std[d] += -w * (z * z * inv_var - T::one()) * inv_b;
        }
        loss += -w * logp;
    }
    loss * inv_b
}

/// Scales each column of `x` [dims x batch] to L2 norm `radius` (HIQL's goal representation
/// uses sqrt(dims)). Writes `y`.
pub fn l2_normalize<T: Float>(x: &[T], dims: usize, radius: f64, y: &mut [T]) {
    let r = T::from_f64(radius);
    for (xc, yc) in x.chunks_exact(dims).zip(y.chunks_exact_mut(dims)) {
        let norm = xc.iter().fold(T::zero(), |a, &v| a + v * v).sqrt().max(T::from_f64(1e-12));
        for (a, b) in xc.iter().zip(yc) {
            *b = r * *a / norm;
        }
    }
}

/// Backward of [`l2_normalize`]: dx = r / |x| (dy - xhat (xhat . dy)).
pub fn l2_normalize_backward<T: Float>(x: &[T], dims: usize, radius: f64, dy: &[T], dx: &mut [T]) {
    let r = T::from_f64(radius);
    for ((xc, dyc), dxc) in x.chunks_exact(dims).zip(dy.chunks_exact(dims)).zip(dx.chunks_exact_mut(dims)) {
        let norm = xc.iter().fold(T::zero(), |a, &v| a + v * v).sqrt().max(T::from_f64(1e-12));
        let dot = xc.iter().zip(dyc).fold(T::zero(), |a, (&u, &g)| a + u * g) / norm;
        for ((&u, &g), d) in xc.iter().zip(dyc).zip(dxc) {
            *d = r / norm * (g - u / norm * dot);
        }
    }
}

/// Softmax cross-entropy over the columns with a target (mean over them), and the argmax
/// accuracy; masked columns get zero gradient. The planner's loss: unlike [`cross_entropy`]
/// it skips padding columns and uses the exact `exp` with plain sums, the order of sums the
/// published planners were trained with (merging the two would change their bits).
pub fn masked_cross_entropy(logits: &[f32], classes: usize, targets: &[Option<usize>], grad: &mut [f32]) -> (f64, f64) {
    let count = targets.iter().filter(|t| t.is_some()).count().max(1) as f32;
    let (mut loss, mut right) = (0.0f64, 0usize);
    for (b, t) in targets.iter().enumerate() {
        let col = &logits[b * classes..(b + 1) * classes];
        let g = &mut grad[b * classes..(b + 1) * classes];
        let Some(t) = *t else {
            g.iter_mut().for_each(|v| *v = 0.0);
            continue;
        };
        let max = col.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
        let mut sum = 0.0f32;
        for (gi, &v) in g.iter_mut().zip(col) {
            *gi = (v - max).exp();
            sum += *gi;
        }
        loss += (sum.ln() + max - col[t]) as f64;
        right += (col[t] >= max) as usize;
        for gi in g.iter_mut() {
            *gi /= sum * count;
        }
        g[t] -= 1.0 / count;
    }
    (loss / count as f64, right as f64 / count as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_columns_get_no_gradient() {
        let logits = [0.5f32, -1.0, 2.0, 0.1, 0.2, 0.3];
        let mut g = [9.0f32; 6];
        let (loss, acc) = masked_cross_entropy(&logits, 3, &[Some(2), None], &mut g);
        assert_eq!(&g[3..], &[0.0, 0.0, 0.0]);
        assert!((g[..3].iter().sum::<f32>()).abs() < 1e-6, "softmax gradient sums to 0");
        let expect = -((2.0f64).exp() / ((0.5f64).exp() + (-1.0f64).exp() + (2.0f64).exp())).ln();
        assert!((loss - expect).abs() < 1e-5, "{loss} vs {expect}");
        assert_eq!(acc, 1.0);
    }
}
