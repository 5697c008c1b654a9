//! Element-wise activations with their backward passes.

use super::Float;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    /// GELU, tanh form: 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3))) (PyTorch's
    /// `approximate="tanh"`), with the fast tanh for f32.
    Gelu,
}

const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;
const GELU_C: f64 = 0.044_715;

/// tanh(sqrt(2/pi) (x + 0.044715 x^3)), the tanh inside GELU.
#[inline(always)]
fn gelu_tanh<T: Float>(x: T) -> T {
    let (k, c) = (T::from_f64(SQRT_2_OVER_PI), T::from_f64(GELU_C));
    (k * (x + c * x * x * x)).tanh_fast()
}

/// GELU(x) from its tanh `t`.
#[inline(always)]
fn gelu_from_tanh<T: Float>(x: T, t: T) -> T {
    T::from_f64(0.5) * x * (T::one() + t)
}

/// GELU'(x) dy from its tanh `t`.
#[inline(always)]
fn gelu_grad_from_tanh<T: Float>(x: T, t: T, dy: T) -> T {
    let (k, c, half, three) = (T::from_f64(SQRT_2_OVER_PI), T::from_f64(GELU_C), T::from_f64(0.5), T::from_f64(3.0));
    let dt = (T::one() - t * t) * k * (T::one() + three * c * x * x);
    dy * (half * (T::one() + t) + half * x * dt)
}

impl Activation {
    /// y = f(x), element-wise.
    pub fn forward<T: Float>(self, x: &[T], y: &mut [T]) {
        super::simd::dispatch(
            #[inline(always)]
            || self.apply(x, y),
        )
    }

    /// dx = f'(x) dy, element-wise (written, not accumulated).
    pub fn backward<T: Float>(self, x: &[T], dy: &[T], dx: &mut [T]) {
        super::simd::dispatch(
            #[inline(always)]
            || self.apply_backward(x, dy, dx),
        )
    }

    /// [`Activation::forward`]'s loop alone, for a caller already inside
    /// [`super::simd::dispatch`] (the same bits).
    #[inline(always)]
    pub(crate) fn apply<T: Float>(self, x: &[T], y: &mut [T]) {
        match self {
            Activation::Relu => {
                x.iter().zip(y.iter_mut()).for_each(|(&a, b)| *b = if a > T::zero() { a } else { T::zero() })
            }
            Activation::Gelu => x.iter().zip(y.iter_mut()).for_each(|(&a, b)| *b = gelu_from_tanh(a, gelu_tanh(a))),
        }
    }

    /// [`Activation::backward`]'s loop alone, for a caller already inside
    /// [`super::simd::dispatch`] (the same bits).
    #[inline(always)]
    pub(crate) fn apply_backward<T: Float>(self, x: &[T], dy: &[T], dx: &mut [T]) {
        match self {
            Activation::Relu => x
                .iter()
                .zip(dy)
                .zip(dx.iter_mut())
                .for_each(|((&a, &g), d)| *d = if a > T::zero() { g } else { T::zero() }),
            Activation::Gelu => x
                .iter()
                .zip(dy)
                .zip(dx.iter_mut())
                .for_each(|((&a, &g), d)| *d = gelu_grad_from_tanh(a, gelu_tanh(a), g)),
        }
    }

    /// y = f(y) in place, element-wise (the same bits as [`Activation::apply`]).
    #[inline(always)]
    pub(crate) fn apply_in_place<T: Float>(self, y: &mut [T]) {
        match self {
            Activation::Relu => y.iter_mut().for_each(|b| *b = if *b > T::zero() { *b } else { T::zero() }),
            Activation::Gelu => y.iter_mut().for_each(|b| *b = gelu_from_tanh(*b, gelu_tanh(*b))),
        }
    }

    /// dy = f'(x) dy in place, element-wise (the same bits as [`Activation::apply_backward`]
    /// into another buffer).
    #[inline(always)]
    pub(crate) fn apply_backward_in_place<T: Float>(self, x: &[T], dy: &mut [T]) {
        match self {
            Activation::Relu => {
                x.iter().zip(dy.iter_mut()).for_each(|(&a, d)| *d = if a > T::zero() { *d } else { T::zero() })
            }
            Activation::Gelu => {
                x.iter().zip(dy.iter_mut()).for_each(|(&a, d)| *d = gelu_grad_from_tanh(a, gelu_tanh(a), *d))
            }
        }
    }
}

/// GELU of `x` into `y` with each element's tanh into `tanh` (for [`gelu_grad_column`]),
/// for a caller already inside [`super::simd::dispatch`]: the same bits as
/// [`Activation::forward`].
#[inline(always)]
pub(crate) fn gelu_column<T: Float>(x: &[T], tanh: &mut [T], y: &mut [T]) {
    for ((&a, t), y) in x.iter().zip(tanh.iter_mut()).zip(y.iter_mut()) {
        *t = gelu_tanh(a);
        *y = gelu_from_tanh(a, *t);
    }
}

/// GELU's backward pass from the kept tanh, for a caller already inside
/// [`super::simd::dispatch`]: the same bits as [`Activation::backward`].
#[inline(always)]
pub(crate) fn gelu_grad_column<T: Float>(x: &[T], tanh: &[T], dy: &[T], dx: &mut [T]) {
    for (((&a, &t), &g), d) in x.iter().zip(tanh).zip(dy).zip(dx.iter_mut()) {
        *d = gelu_grad_from_tanh(a, t, g);
    }
}

/// GELU of `pre + bias` for a `[features x batch]` block, in one pass: adds each feature's
/// bias into `pre` (the Linear layer's own bias pass, moved here), writes the GELU into `y`
/// and each element's tanh into `tanh` for [`gelu_backward_from_tanh`]. The same operations
/// as `Linear::forward` then [`Activation::forward`], so the same bits.
pub fn gelu_forward_with_bias<T: Float>(pre: &mut [T], bias: &[T], y: &mut [T], tanh: &mut [T]) {
    let f = bias.len();
    assert!(
        pre.len().is_multiple_of(f) && y.len() == pre.len() && tanh.len() == pre.len(),
        "GELU: buffers of {} and {} values for {f} features",
        pre.len(),
        y.len()
    );
    super::simd::dispatch(
        #[inline(always)]
        || {
            for ((p, y), t) in pre.chunks_exact_mut(f).zip(y.chunks_exact_mut(f)).zip(tanh.chunks_exact_mut(f)) {
                for (a, &b) in p.iter_mut().zip(bias) {
                    *a += b;
                }
                gelu_column(p, t, y);
            }
        },
    )
}

/// GELU's backward pass from the tanh values [`gelu_forward_with_bias`] kept: the same
/// operations as [`Activation::backward`] without computing tanh again, so the same bits.
pub fn gelu_backward_from_tanh<T: Float>(x: &[T], tanh: &[T], dy: &[T], dx: &mut [T]) {
    assert!(
        tanh.len() == x.len() && dy.len() == x.len() && dx.len() == x.len(),
        "GELU backward: buffers differ in length"
    );
    super::simd::dispatch(
        #[inline(always)]
        || gelu_grad_column(x, tanh, dy, dx),
    )
}
