//! One attention layer's forward and backward (d 128, 4 heads, batch 64 x 32) in a loop,
//! through faer's products and the fused loops, for profiling and a side-by-side timing:
//! `taskset -c 0 cargo bench -q -p learner --bench attention_step -- [REPS]`.
use learner::nn::attention::{AttentionCache, AttentionProducts, CausalSelfAttention};
use learner::nn::Params;
use qphil_data::rng::Rng;

fn main() {
    let reps: usize = std::env::args().skip(1).find(|a| a != "--bench").map_or(50, |s| s.parse().expect("REPS"));
    let (d, heads, batch, len) = (128, 4, 64, 32);
    let mut rng = Rng::new(0);
    let mut params = Params::<f32>::new();
    let attn = CausalSelfAttention::new(&mut params, d, heads, &mut rng);
    let x: Vec<f32> = (0..d * batch * len).map(|_| rng.normal() as f32).collect();
    let dy: Vec<f32> = (0..d * batch * len).map(|_| rng.normal() as f32).collect();
    let (mut y, mut dx) = (vec![0.0f32; x.len()], vec![0.0f32; x.len()]);
    for products in
        [AttentionProducts::Faer, AttentionProducts::Fused, AttentionProducts::Faer, AttentionProducts::Fused]
    {
        let mut cache = AttentionCache::default();
        let (mut fwd, mut bwd) = (f64::MAX, f64::MAX);
        for _ in 0..reps {
            let t = std::time::Instant::now();
            attn.forward_with(products, &params.values, &x, batch, len, &mut cache, &mut y);
            fwd = fwd.min(t.elapsed().as_secs_f64());
            let t = std::time::Instant::now();
            let Params { values, grads } = &mut params;
            attn.backward_with(products, values, grads, &x, batch, len, &mut cache, &dy, &mut dx);
            bwd = bwd.min(t.elapsed().as_secs_f64());
        }
        println!("{products:?}: forward {:.2} ms, backward {:.2} ms (best of {reps})", fwd * 1e3, bwd * 1e3);
    }
}
