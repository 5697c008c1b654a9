//! Two threads for large products: the same numbers run to run, and close to one thread's.
//! (Its own test binary: the thread count is process-wide.)

use learner::nn::activation::Activation;
use learner::nn::adam::{Adam, AdamConfig};
use learner::nn::loss::mse;
use learner::nn::mlp::{Mlp, MlpCache, MlpConfig};
use learner::nn::Params;
use qphil_data::rng::Rng;

fn run(threads: usize) -> Vec<f32> {
    learner::nn::set_threads(threads);
    let mut rng = Rng::new(3);
    let mut params = Params::<f32>::new();
    // 512 x 512 at batch 1024: 268M multiply-adds per product, above the threshold.
    let mlp = Mlp::new(
        &mut params,
        MlpConfig { widths: vec![58, 512, 512, 8], activation: Activation::Gelu, layer_norm: true },
        &mut rng,
    );
    let mut opt = Adam::new(AdamConfig::default(), &params);
    let x: Vec<f32> = (0..58 * 1024).map(|_| rng.normal() as f32).collect();
    let y: Vec<f32> = (0..8 * 1024).map(|_| rng.normal() as f32).collect();
    let mut cache = MlpCache::default();
    let mut g = vec![0.0f32; 8 * 1024];
    for _ in 0..3 {
        params.zero_grad();
        let out = mlp.forward(&params.values, &x, 1024, &mut cache);
        mse(out, &y, &mut g);
        let Params { values, grads } = &mut params;
        mlp.backward(values, grads, &x, 1024, &mut cache, &g, None);
        opt.step(&mut params);
    }
    params.values
}

#[test]
fn two_threads_are_deterministic_and_agree_with_one() {
    let one = run(1);
    let a = run(2);
    let b = run(2);
    assert_eq!(learner::nn::threads(), 2);
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "two-thread runs differ");
    let worst = one.iter().zip(&a).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "one vs two threads differ by {worst}");
}
