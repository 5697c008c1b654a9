//! Attention, the GPT and the remaining losses: gradient checks in f64, the GPT learning a
//! sequence, and key/value-cache decoding against the full forward pass.

use learner::nn::adam::{Adam, AdamConfig};
use learner::nn::attention::{AttentionCache, AttentionProducts, CausalSelfAttention};
use learner::nn::fused_attention;
use learner::nn::gpt::{Gpt, GptCache, GptConfig};
use learner::nn::loss::{cross_entropy, expectile, l2_normalize, l2_normalize_backward, weighted_gaussian_nll};
use learner::nn::Params;
use qphil_data::rng::Rng;

fn randn(n: usize, rng: &mut Rng) -> Vec<f64> {
    (0..n).map(|_| rng.normal()).collect()
}

fn rel(a: f64, n: f64) -> f64 {
    (a - n).abs() / (a.abs() + n.abs()).max(1e-8)
}

/// Worst relative error over a gradient, each entry measured against max(|a| + |n|, 1e-3 x
/// the largest |n|): central differences carry an absolute round-off of about 1e-10 here,
/// which would swamp entries that are exactly or nearly zero (a key bias has an exactly zero
/// gradient: softmax ignores a shift of all scores).
fn worst_scaled(analytic: &[f64], numeric: &[f64]) -> f64 {
    let scale = 1e-3 * numeric.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    analytic
        .iter()
        .zip(numeric)
        .map(|(&a, &n)| (a - n).abs() / (a.abs() + n.abs()).max(scale).max(1e-12))
        .fold(0.0, f64::max)
}

/// Central-difference derivative of `f` along coordinate i of `v`.
fn numeric(v: &mut [f64], i: usize, f: &mut dyn FnMut(&[f64]) -> f64) -> f64 {
    let h = 1e-6;
    let keep = v[i];
    v[i] = keep + h;
    let up = f(v);
    v[i] = keep - h;
    let down = f(v);
    v[i] = keep;
    (up - down) / (2.0 * h)
}

#[test]
fn attention_gradients() {
    let mut rng = Rng::new(1);
    let mut params = Params::<f64>::new();
    let attn = CausalSelfAttention::new(&mut params, 8, 2, &mut rng);
    let (batch, len) = (2, 4);
    let mut x = randn(8 * batch * len, &mut rng);
    let r = randn(8 * batch * len, &mut rng);
    let loss = |p: &[f64], x: &[f64]| {
        let mut c = AttentionCache::default();
        let mut y = vec![0.0; 8 * batch * len];
        attn.forward(p, x, batch, len, &mut c, &mut y);
        y.iter().zip(&r).map(|(a, b)| a * b).sum::<f64>()
    };
    let mut c = AttentionCache::default();
    let mut y = vec![0.0; 8 * batch * len];
    attn.forward(&params.values, &x, batch, len, &mut c, &mut y);
    let mut dx = vec![0.0; x.len()];
    let values = params.values.clone();
    attn.backward(&values, &mut params.grads, &x, batch, len, &mut c, &r, &mut dx);
    let mut p = params.values.clone();
    let xx = x.clone();
    let num_p: Vec<f64> = (0..p.len()).map(|i| numeric(&mut p, i, &mut |p| loss(p, &xx))).collect();
    let pv = params.values.clone();
    let num_x: Vec<f64> = (0..x.len()).map(|i| numeric(&mut x, i, &mut |x| loss(&pv, x))).collect();
    let worst = worst_scaled(&params.grads, &num_p).max(worst_scaled(&dx, &num_x));
    assert!(worst < 1e-5, "attention: worst relative error {worst:e}");
    // Causality: changing the last position leaves the outputs of the earlier ones alone.
    let mut x2 = x.clone();
    for v in &mut x2[8 * (len - 1)..8 * len] {
        *v += 1.0;
    }
    let mut y2 = vec![0.0; y.len()];
    attn.forward(&params.values, &x2, batch, len, &mut AttentionCache::default(), &mut y2);
    assert_eq!(&y[..8 * (len - 1)], &y2[..8 * (len - 1)]);
    assert_ne!(&y[8 * (len - 1)..8 * len], &y2[8 * (len - 1)..8 * len]);
}

/// The fused f32 attention loops give faer's bits: outputs, input gradients and parameter
/// gradients, over head widths 16 and 32, lengths with and without whole 16-key chunks and
/// whole 8-column blocks. (The f64 gradient check above covers faer's path.)
#[test]
fn fused_attention_matches_faer_bit_for_bit() {
    if !fused_attention::available(16) {
        eprintln!("skipped: this CPU has no AVX-512F, so the fused attention loops never run here");
        return;
    }
    for (dim, heads, batch, len) in
        [(128, 4, 3, 32), (64, 4, 2, 32), (32, 2, 2, 13), (64, 2, 2, 64), (32, 1, 1, 5), (32, 2, 1, 1), (64, 2, 2, 41)]
    {
        let mut rng = Rng::new(dim as u64 + len as u64);
        let mut params = Params::<f32>::new();
        let attn = CausalSelfAttention::new(&mut params, dim, heads, &mut rng);
        let x: Vec<f32> = (0..dim * batch * len).map(|_| rng.normal() as f32).collect();
        let dy: Vec<f32> = (0..dim * batch * len).map(|_| rng.normal() as f32).collect();
        let run = |products| {
            let mut p = params.clone();
            let (mut y, mut dx) = (vec![0.0f32; x.len()], vec![0.0f32; x.len()]);
            let mut cache = AttentionCache::default();
            attn.forward_with(products, &p.values, &x, batch, len, &mut cache, &mut y);
            let Params { values, grads } = &mut p;
            attn.backward_with(products, values, grads, &x, batch, len, &mut cache, &dy, &mut dx);
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<u32>>();
            (bits(&y), bits(&dx), bits(&p.grads))
        };
        let (faer, fused) = (run(AttentionProducts::Faer), run(AttentionProducts::Fused));
        let shape = format!("d {dim}, {heads} heads, {batch} x {len}");
        assert!(faer.0 == fused.0, "outputs differ ({shape})");
        assert!(faer.1 == fused.1, "input gradients differ ({shape})");
        assert!(faer.2 == fused.2, "parameter gradients differ ({shape})");
        assert!(faer.0.iter().any(|&b| b != 0), "outputs all zero ({shape})");
    }
    assert_eq!(AttentionProducts::best::<f32>(32), AttentionProducts::Fused);
    assert_eq!(AttentionProducts::best::<f32>(8), AttentionProducts::Faer);
    assert_eq!(AttentionProducts::best::<f64>(32), AttentionProducts::Faer);
}

fn tiny_gpt(params: &mut Params<f64>) -> Gpt {
    Gpt::new(params, GptConfig { vocab: 5, context: 6, dim: 8, heads: 2, layers: 2 }, &mut Rng::new(2))
}

#[test]
fn gpt_gradients() {
    let mut params = Params::<f64>::new();
    let gpt = tiny_gpt(&mut params);
    let (batch, len) = (2, 5);
    let tokens = vec![0, 3, 1, 4, 2, 1, 1, 0, 3, 2];
    let targets = vec![3, 1, 4, 2, 0, 1, 0, 3, 2, 4];
    let loss = |p: &[f64]| {
        let mut c = GptCache::default();
        let logits = gpt.forward(p, &tokens, batch, len, &mut c).to_vec();
        let mut g = vec![0.0; logits.len()];
        cross_entropy(&logits, 5, &targets, &mut g)
    };
    let mut c = GptCache::default();
    let logits = gpt.forward(&params.values, &tokens, batch, len, &mut c).to_vec();
    let mut dlogits = vec![0.0; logits.len()];
    cross_entropy(&logits, 5, &targets, &mut dlogits);
    let values = params.values.clone();
    gpt.backward(&values, &mut params.grads, &tokens, batch, len, &mut c, &dlogits);
    let mut p = params.values.clone();
    // Every parameter of a tiny model; tokens never seen have zero gradients both ways.
    let num: Vec<f64> = (0..p.len()).map(|i| numeric(&mut p, i, &mut |p| loss(p))).collect();
    let worst = worst_scaled(&params.grads, &num);
    assert!(worst < 1e-5, "gpt: worst relative error {worst:e}");
}

#[test]
fn loss_gradients() {
    let mut rng = Rng::new(3);
    // Cross-entropy.
    let mut logits = randn(12, &mut rng);
    let targets = [2usize, 0, 3];
    let mut g = vec![0.0; 12];
    cross_entropy(&logits, 4, &targets, &mut g);
    for i in 0..12 {
        let n = numeric(&mut logits, i, &mut |l| cross_entropy(l, 4, &targets, &mut [0.0; 12]));
        assert!(rel(g[i], n) < 1e-6, "cross-entropy {i}: {} vs {n}", g[i]);
    }
    // Expectile.
    let mut pred = randn(10, &mut rng);
    let target = randn(10, &mut rng);
    let mut g = vec![0.0; 10];
    expectile(&pred, &target, 0.7, None, &mut g);
    for i in 0..10 {
        let n = numeric(&mut pred, i, &mut |p| expectile(p, &target, 0.7, None, &mut [0.0; 10]));
        assert!(rel(g[i], n) < 1e-6, "expectile {i}");
    }
    // Expectile weights: tau above the target, 1 - tau below.
    let mut g = [0.0; 2];
    let l: f64 = expectile(&[0.0, 0.0], &[1.0, -1.0], 0.9, None, &mut g);
    assert!((l - (0.9 + 0.1) / 2.0).abs() < 1e-12);
    // With a side given (HIQL's advantage), its sign picks the weight, not the residual's.
    let l: f64 = expectile(&[0.0, 0.0], &[1.0, -1.0], 0.9, Some(&[1.0, 1.0]), &mut g);
    assert!((l - 0.9).abs() < 1e-12, "{l}");
    assert!((g[0] + 0.9).abs() < 1e-12 && (g[1] - 0.9).abs() < 1e-12, "{g:?}");
    let side = randn(10, &mut rng);
    let mut g = vec![0.0; 10];
    expectile(&pred, &target, 0.7, Some(&side), &mut g);
    for i in 0..10 {
        let n = numeric(&mut pred, i, &mut |p| expectile(p, &target, 0.7, Some(&side), &mut [0.0; 10]));
        assert!(rel(g[i], n) < 1e-6, "expectile with a side {i}");
    }
    // Gaussian NLL with learned log-std, weighted.
    let (dims, batch) = (3, 4);
    let mut mean = randn(dims * batch, &mut rng);
    let mut log_std: Vec<f64> = randn(dims, &mut rng).into_iter().map(|v| 0.3 * v).collect();
    let actions = randn(dims * batch, &mut rng);
    let weights = [1.0, 0.5, 2.0, 0.1];
    let (mut gm, mut gs) = (vec![0.0; dims * batch], vec![0.0; dims]);
    let value = weighted_gaussian_nll(&mean, &log_std, &actions, &weights, &mut gm, &mut gs);
    // Against the closed form for one sample.
    let mut by_hand = 0.0;
    for b in 0..batch {
        let mut lp = 0.0;
        for d in 0..dims {
            let s = log_std[d].exp();
            let z = (actions[b * dims + d] - mean[b * dims + d]) / s;
            lp += -0.5 * z * z - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        }
        by_hand += -weights[b] * lp / batch as f64;
    }
    assert!((value - by_hand).abs() < 1e-12);
    for i in 0..mean.len() {
        let ls = log_std.clone();
        let n = numeric(&mut mean, i, &mut |m| {
            weighted_gaussian_nll(m, &ls, &actions, &weights, &mut vec![0.0; dims * batch], &mut vec![0.0; dims])
        });
        assert!(rel(gm[i], n) < 1e-6, "gaussian mean {i}");
    }
    for i in 0..dims {
        let m = mean.clone();
        let n = numeric(&mut log_std, i, &mut |s| {
            weighted_gaussian_nll(&m, s, &actions, &weights, &mut vec![0.0; dims * batch], &mut vec![0.0; dims])
        });
        assert!(rel(gs[i], n) < 1e-6, "gaussian log_std {i}");
    }
    // L2 normalisation to radius sqrt(10).
    let mut x = randn(10 * 2, &mut rng);
    let r: Vec<f64> = randn(20, &mut rng);
    let radius = 10f64.sqrt();
    let mut y = vec![0.0; 20];
    l2_normalize(&x, 10, radius, &mut y);
    assert!((y[..10].iter().map(|v| v * v).sum::<f64>().sqrt() - radius).abs() < 1e-12);
    let mut dx = vec![0.0; 20];
    l2_normalize_backward(&x, 10, radius, &r, &mut dx);
    for i in 0..20 {
        let n = numeric(&mut x, i, &mut |x| {
            let mut y = vec![0.0; 20];
            l2_normalize(x, 10, radius, &mut y);
            y.iter().zip(&r).map(|(a, b)| a * b).sum()
        });
        assert!(rel(dx[i], n) < 1e-6, "l2 {i}");
    }
}

/// The GPT learns a short deterministic sequence by teacher forcing, and greedy decoding
/// with the key/value cache reproduces it.
#[test]
fn gpt_learns_a_sequence_and_the_cache_matches_the_full_pass() {
    let seq = [1usize, 4, 2, 7, 3, 3, 6, 0, 5, 2, 1, 4];
    let mut rng = Rng::new(4);
    let mut params = Params::<f32>::new();
    let gpt = Gpt::new(&mut params, GptConfig { vocab: 8, context: 12, dim: 32, heads: 4, layers: 2 }, &mut rng);
    let mut opt = Adam::new(AdamConfig { lr: 3e-3, ..Default::default() }, &params);
    let (inputs, targets) = (&seq[..11], &seq[1..]);
    let mut cache = GptCache::default();
    let mut dlogits = vec![0.0f32; 8 * 11];
    let mut loss = f32::NAN;
    for _ in 0..300 {
        params.zero_grad();
        let logits = gpt.forward(&params.values, inputs, 1, 11, &mut cache).to_vec();
        loss = cross_entropy(&logits, 8, targets, &mut dlogits);
        let values = params.values.clone();
        gpt.backward(&values, &mut params.grads, inputs, 1, 11, &mut cache, &dlogits);
        opt.step(&mut params);
    }
    assert!(loss < 0.05, "loss after 300 steps {loss}");
    // Greedy generation from the first token.
    let mut dec = gpt.decoder::<f32>(1);
    let mut out = vec![seq[0]];
    for _ in 0..11 {
        let logits = gpt.step(&params.values, &[*out.last().unwrap()], &mut dec);
        let next = (0..8).max_by(|&a, &b| logits[a].partial_cmp(&logits[b]).unwrap()).unwrap();
        out.push(next);
    }
    assert_eq!(out, seq);
    // Step-by-step logits equal the full forward pass (two sequences at once).
    let batch_tokens = [3usize, 1, 4, 1, 5, 2, 6, 5, 3, 5];
    let full = gpt.forward(&params.values, &batch_tokens, 2, 5, &mut cache).to_vec();
    let mut dec = gpt.decoder::<f32>(2);
    for t in 0..5 {
        let logits = gpt.step(&params.values, &[batch_tokens[t], batch_tokens[5 + t]], &mut dec).to_vec();
        for b in 0..2 {
            for v in 0..8 {
                let a = logits[b * 8 + v];
                let f = full[(b * 5 + t) * 8 + v];
                assert!((a - f).abs() < 1e-4 * (1.0 + f.abs()), "t {t} b {b} v {v}: {a} vs {f}");
            }
        }
    }
}

#[test]
fn gpt_checkpoints_round_trip() {
    use learner::nn::checkpoint::{expect_tensors, from_bytes, to_bytes};
    let cfg = GptConfig { vocab: 7, context: 5, dim: 8, heads: 2, layers: 2 };
    let mut a = Params::<f32>::new();
    let gpt = Gpt::new(&mut a, cfg.clone(), &mut Rng::new(1));
    let tensors = gpt.tensors(&a.values, "planner");
    assert_eq!(
        tensors.iter().map(|t| t.data.len()).sum::<usize>(),
        a.len(),
        "every parameter is in the checkpoint once"
    );
    let bytes = to_bytes(&tensors, &serde_json::json!({"vocab": 7}));
    let mut b = Params::<f32>::new();
    let gpt2 = Gpt::new(&mut b, cfg, &mut Rng::new(2));
    let (t, _) = from_bytes(&bytes).unwrap();
    let named = expect_tensors(t, &gpt2.tensor_shapes("planner")).unwrap();
    gpt2.load_tensors(&mut b.values, &named, "planner");
    assert_eq!(a.values, b.values);
}
