//! The bf16 and int8 inference copies of an MLP stay close to the f32 network they came from.

use learner::nn::activation::Activation;
use learner::nn::bf16::MlpBf16;
use learner::nn::int8::MlpInt8;
use learner::nn::mlp::{Mlp, MlpCache, MlpConfig};
use learner::nn::Params;
use qphil_data::rng::Rng;

/// Worst absolute error of `approx` against the f32 MLP over 20 random inputs, and the
/// largest f32 output.
fn worst_error(
    widths: &[usize],
    ln: bool,
    rng: &mut Rng,
    mut approx: impl FnMut(&Mlp, &[f32], &[f32]) -> Vec<f32>,
) -> (f32, f32) {
    let mut params = Params::<f32>::new();
    let mlp =
        Mlp::new(&mut params, MlpConfig { widths: widths.to_vec(), activation: Activation::Gelu, layer_norm: ln }, rng);
    let mut cache = MlpCache::default();
    let (mut worst, mut scale) = (0.0f32, 0.0f32);
    for _ in 0..20 {
        let x: Vec<f32> = (0..widths[0]).map(|_| rng.normal() as f32).collect();
        let exact = mlp.forward(&params.values, &x, 1, &mut cache).to_vec();
        let got = approx(&mlp, &params.values, &x);
        assert_eq!(got.len(), exact.len());
        for (a, e) in got.iter().zip(&exact) {
            worst = worst.max((a - e).abs());
            scale = scale.max(e.abs());
        }
    }
    (worst, scale)
}

/// An inference copy (`approx`) stays within `tolerance` of the f32 MLP's largest output,
/// on a 512-wide MLP with LayerNorm and a small one without, and really differs from it.
fn assert_copy_close(seed: u64, tolerance: f32, mut approx: impl FnMut(&Mlp, &[f32], &[f32]) -> Vec<f32>) {
    let mut rng = Rng::new(seed);
    for (widths, ln) in [(vec![58, 512, 512, 512, 8], true), (vec![7, 100, 30, 3], false)] {
        let (worst, scale) = worst_error(&widths, ln, &mut rng, &mut approx);
        assert!(scale > 0.0);
        assert!(worst <= tolerance * scale, "{widths:?}: worst error {worst} against outputs up to {scale}");
        assert!(worst > 0.0, "the weights really are rounded");
    }
}

#[test]
fn bf16_copy_matches_the_f32_mlp() {
    assert_copy_close(3, 2e-2, |mlp, p, x| MlpBf16::new(mlp, p).forward(x).to_vec());
}

#[test]
fn int8_copy_matches_the_f32_mlp() {
    assert_copy_close(4, 5e-2, |mlp, p, x| MlpInt8::new(mlp, p).forward(x).to_vec());
}

#[test]
fn int8_copy_propagates_a_non_finite_input() {
    let mut rng = Rng::new(6);
    let mut params = Params::<f32>::new();
    let mlp = Mlp::new(
        &mut params,
        MlpConfig { widths: vec![5, 16, 2], activation: Activation::Gelu, layer_norm: true },
        &mut rng,
    );
    let mut copy = MlpInt8::new(&mlp, &params.values);
    let mut x = vec![0.5f32; 5];
    assert!(copy.forward(&x).iter().all(|v| v.is_finite()));
    x[3] = f32::NAN;
    assert!(copy.forward(&x).iter().all(|v| v.is_nan()), "NaN in, NaN out");
    x[3] = f32::INFINITY;
    assert!(copy.forward(&x).iter().all(|v| v.is_nan()));
    x[3] = 0.5;
    assert!(copy.forward(&x).iter().all(|v| v.is_finite()), "and a good input after that is fine again");
}
