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
