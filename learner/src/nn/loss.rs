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
