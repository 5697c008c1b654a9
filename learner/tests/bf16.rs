//! The bf16 inference copy of an MLP stays close to the f32 network it came from.

use learner::nn::activation::Activation;
use learner::nn::bf16::MlpBf16;
use learner::nn::mlp::{Mlp, MlpCache, MlpConfig};
use learner::nn::Params;
use sim_workers::rng::Rng;

#[test]
fn bf16_copy_matches_the_f32_mlp() {
    let mut rng = Rng::new(3);
    for (widths, ln) in [(vec![58, 512, 512, 512, 8], true), (vec![7, 100, 30, 3], false)] {
        let mut params = Params::<f32>::new();
        let mlp = Mlp::new(&mut params, MlpConfig { widths: widths.clone(), activation: Activation::Gelu, layer_norm: ln }, &mut rng);
        let mut copy = MlpBf16::new(&mlp, &params.values);
        let mut cache = MlpCache::default();
        let (mut worst, mut scale) = (0.0f32, 0.0f32);
        for _ in 0..20 {
            let x: Vec<f32> = (0..widths[0]).map(|_| rng.normal() as f32).collect();
            let exact = mlp.forward(&params.values, &x, 1, &mut cache).to_vec();
            let approx = copy.forward(&x);
            assert_eq!(approx.len(), exact.len());
            for (a, e) in approx.iter().zip(&exact) {
                worst = worst.max((a - e).abs());
                scale = scale.max(e.abs());
            }
        }
        assert!(scale > 0.0);
        assert!(worst <= 2e-2 * scale, "{widths:?}: worst error {worst} against outputs up to {scale}");
        assert!(worst > 0.0, "the weights really are rounded");
    }
}
