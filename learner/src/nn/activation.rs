//! Element-wise activations with their backward passes.

use super::Float;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Relu,
    /// GELU, tanh form: 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3))) (PyTorch's
    /// `approximate="tanh"`), with the fast tanh for f32.
    Gelu,
}

const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;
const GELU_C: f64 = 0.044_715;

impl Activation {
    /// y = f(x), element-wise.
    pub fn forward<T: Float>(self, x: &[T], y: &mut [T]) {
        super::simd::dispatch(#[inline(always)] || match self {
            Activation::Relu => x.iter().zip(y.iter_mut()).for_each(|(&a, b)| *b = if a > T::zero() { a } else { T::zero() }),
            Activation::Gelu => {
                let (k, c, half) = (T::from_f64(SQRT_2_OVER_PI), T::from_f64(GELU_C), T::from_f64(0.5));
                x.iter().zip(y.iter_mut()).for_each(|(&a, b)| {
                    let t = (k * (a + c * a * a * a)).tanh_fast();
                    *b = half * a * (T::one() + t);
                })
            }
        })
    }

    /// dx = f'(x) dy, element-wise (written, not accumulated).
    pub fn backward<T: Float>(self, x: &[T], dy: &[T], dx: &mut [T]) {
        super::simd::dispatch(#[inline(always)] || match self {
            Activation::Relu => x.iter().zip(dy).zip(dx.iter_mut()).for_each(|((&a, &g), d)| *d = if a > T::zero() { g } else { T::zero() }),
            Activation::Gelu => {
                let (k, c, half, three) = (T::from_f64(SQRT_2_OVER_PI), T::from_f64(GELU_C), T::from_f64(0.5), T::from_f64(3.0));
                x.iter().zip(dy).zip(dx.iter_mut()).for_each(|((&a, &g), d)| {
                    let t = (k * (a + c * a * a * a)).tanh_fast();
                    let dt = (T::one() - t * t) * k * (T::one() + three * c * a * a);
                    *d = g * (half * (T::one() + t) + half * a * dt);
                })
            }
        })
    }
}

/// GELU of `pre + bias` for a `[features x batch]` block, in one pass: adds each feature's
/// bias into `pre` (the Linear layer's own bias pass, moved here), writes the GELU into `y`
/// and each element's tanh into `tanh` for [`gelu_backward_from_tanh`]. The same operations
/// as `Linear::forward` then [`Activation::forward`], so the same bits.
pub fn gelu_forward_with_bias<T: Float>(pre: &mut [T], bias: &[T], y: &mut [T], tanh: &mut [T]) {
    let f = bias.len();
    assert!(pre.len() % f == 0 && y.len() == pre.len() && tanh.len() == pre.len(), "GELU: buffers of {} and {} values for {f} features", pre.len(), y.len());
    let (k, c, half) = (T::from_f64(SQRT_2_OVER_PI), T::from_f64(GELU_C), T::from_f64(0.5));
    super::simd::dispatch(#[inline(always)] || {
        for ((p, y), t) in pre.chunks_exact_mut(f).zip(y.chunks_exact_mut(f)).zip(tanh.chunks_exact_mut(f)) {
            for (((a, &b), y), t) in p.iter_mut().zip(bias).zip(y.iter_mut()).zip(t.iter_mut()) {
                *a += b;
                let x = *a;
                *t = (k * (x + c * x * x * x)).tanh_fast();
                *y = half * x * (T::one() + *t);
            }
        }
    })
}

/// GELU's backward pass from the tanh values [`gelu_forward_with_bias`] kept: the same
/// operations as [`Activation::backward`] without computing tanh again, so the same bits.
pub fn gelu_backward_from_tanh<T: Float>(x: &[T], tanh: &[T], dy: &[T], dx: &mut [T]) {
    assert!(tanh.len() == x.len() && dy.len() == x.len() && dx.len() == x.len(), "GELU backward: buffers differ in length");
    let (k, c, half, three) = (T::from_f64(SQRT_2_OVER_PI), T::from_f64(GELU_C), T::from_f64(0.5), T::from_f64(3.0));
    super::simd::dispatch(#[inline(always)] || {
        for (((&a, &t), &g), d) in x.iter().zip(tanh).zip(dy).zip(dx.iter_mut()) {
            let dt = (T::one() - t * t) * k * (T::one() + three * c * a * a);
            *d = g * (half * (T::one() + t) + half * a * dt);
        }
    })
}
