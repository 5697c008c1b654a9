//! Profiling aid for the int8 inference copy: runs the MLP 58 -> 512x3 -> 8 batch-1 forward
//! pass N times (`perf record cargo bench -q -p learner --bench int8_infer -- 200000`)
//! and prints the median of 200 timed calls.
use learner::nn::activation::Activation;
use learner::nn::int8::MlpInt8;
use learner::nn::mlp::{Mlp, MlpConfig};
use learner::nn::Params;
use qphil_data::rng::Rng;
use std::time::Instant;

fn main() {
    let n: usize = std::env::args()
        .skip(1)
        .find(|a| a != "--bench")
        .map(|a| a.parse().expect("N: a number of calls"))
        .unwrap_or(100_000);
    let mut rng = Rng::new(0);
    let mut params = Params::<f32>::new();
    let mlp = Mlp::new(
        &mut params,
        MlpConfig { widths: vec![58, 512, 512, 512, 8], activation: Activation::Gelu, layer_norm: true },
        &mut rng,
    );
    let mut copy = MlpInt8::new(&mlp, &params.values);
    let x: Vec<f32> = (0..58).map(|_| rng.normal() as f32).collect();
    let mut ts = Vec::with_capacity(200);
    for i in 0..n {
        let t0 = Instant::now();
        std::hint::black_box(copy.forward(std::hint::black_box(&x)));
        if i >= n - 200 {
            ts.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    ts.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!("int8 batch-1 forward: median {:.2} us over the last 200 of {n} calls", ts[ts.len() / 2]);
}
