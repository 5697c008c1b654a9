//! GPT train steps in a loop (the shape of `qphil bench nn`), for profiling: `perf record
//! taskset -c 0 cargo bench -q -p learner --bench gpt_step -- [STEPS]`.
use learner::nn::adam::{Adam, AdamConfig};
use learner::nn::gpt::{Gpt, GptCache, GptConfig};
use learner::nn::loss::cross_entropy;
use learner::nn::Params;
use qphil_data::rng::Rng;

fn main() {
    let steps: usize = std::env::args().skip(1).find(|a| a != "--bench").map_or(40, |s| s.parse().expect("STEPS"));
    let (batch, ctx) = (64, 32);
    let mut rng = Rng::new(0);
    let mut params = Params::<f32>::new();
    let gpt = Gpt::new(&mut params, GptConfig { vocab: 64, context: ctx, dim: 128, heads: 4, layers: 2 }, &mut rng);
    let mut opt = Adam::new(AdamConfig { weight_decay: 0.01, ..Default::default() }, &params);
    let seqs: Vec<usize> = (0..batch * (ctx + 1)).map(|_| rng.below(64)).collect();
    let (mut inputs, mut targets) = (Vec::new(), Vec::new());
    for b in 0..batch {
        inputs.extend_from_slice(&seqs[b * (ctx + 1)..b * (ctx + 1) + ctx]);
        targets.extend_from_slice(&seqs[b * (ctx + 1) + 1..(b + 1) * (ctx + 1)]);
    }
    let mut cache = GptCache::default();
    let mut dlogits = vec![0.0f32; 64 * batch * ctx];
    let t = std::time::Instant::now();
    for _ in 0..steps {
        params.zero_grad();
        let logits = gpt.forward(&params.values, &inputs, batch, ctx, &mut cache);
        cross_entropy(logits, 64, &targets, &mut dlogits);
        let Params { values, grads } = &mut params;
        gpt.backward(values, grads, &inputs, batch, ctx, &mut cache, &dlogits);
        opt.step(&mut params);
    }
    println!("{:.2} ms per step", t.elapsed().as_secs_f64() * 1e3 / steps as f64);
}
