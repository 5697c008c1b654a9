//! Token embeddings and causal multi-head self-attention, with a key/value cache for
//! generating one position at a time.
//!
//! Sequences of a batch are laid out as columns `b * T + t` of a `[d x (B T)]` matrix.

use sim_workers::rng::Rng;

use super::linear::Linear;
use super::{Float, Params};

/// An embedding table `[d x vocab]` (column v is the vector of token v).
#[derive(Clone, Debug, PartialEq)]
pub struct Embedding {
    pub dim: usize,
    pub vocab: usize,
    pub offset: usize,
}

impl Embedding {
    /// N(0, 1) init scaled by 0.02 (GPT-2's).
    pub fn new<T: Float>(params: &mut Params<T>, vocab: usize, dim: usize, rng: &mut Rng) -> Embedding {
        let offset = params.alloc(vocab * dim);
        for v in &mut params.values[offset..offset + vocab * dim] {
            *v = T::from_f64(0.02 * rng.normal());
        }
        Embedding { dim, vocab, offset }
    }

    /// The vector of token `id`.
    pub fn row<'a, T>(&self, params: &'a [T], id: usize) -> &'a [T] {
        assert!(id < self.vocab, "token {id} out of range ({} tokens)", self.vocab);
        &params[self.offset + id * self.dim..self.offset + (id + 1) * self.dim]
    }

    /// Adds the vector of `id` into `grads` scaled by `dy`.
    pub fn accumulate<T: Float>(&self, grads: &mut [T], id: usize, dy: &[T]) {
        let g = &mut grads[self.offset + id * self.dim..self.offset + (id + 1) * self.dim];
        for (a, &b) in g.iter_mut().zip(dy) {
            *a += b;
        }
    }
}

/// Causal multi-head self-attention: a fused q/k/v projection, scaled dot-product attention
/// over earlier positions, an output projection.
#[derive(Clone, Debug, PartialEq)]
pub struct CausalSelfAttention {
    pub dim: usize,
    pub heads: usize,
    pub qkv: Linear,
    pub proj: Linear,
}

/// Buffers of one forward pass, kept for the backward pass.
#[derive(Clone, Debug, Default)]
pub struct AttentionCache<T> {
    pub qkv: Vec<T>,
    /// Attention weights, [B][H][T][T] (row t over keys s <= t).
    pub probs: Vec<T>,
    pub mixed: Vec<T>,
    d_mixed: Vec<T>,
    d_qkv: Vec<T>,
}

/// Keys and values of the positions generated so far, per sequence, for step-by-step decoding.
#[derive(Clone, Debug, Default)]
pub struct KvCache<T> {
    pub keys: Vec<T>,
    pub values: Vec<T>,
    pub max_len: usize,
    pub batch: usize,
    pub len: usize,
}

impl CausalSelfAttention {
    pub fn new<T: Float>(params: &mut Params<T>, dim: usize, heads: usize, rng: &mut Rng) -> CausalSelfAttention {
        assert!(dim % heads == 0, "model width {dim} is not a multiple of {heads} heads");
        CausalSelfAttention { dim, heads, qkv: Linear::new(params, dim, 3 * dim, rng), proj: Linear::new(params, dim, dim, rng) }
    }

    fn head_dim(&self) -> usize {
        self.dim / self.heads
    }

    /// y `[d x (B T)]` = attention of x over its own causal prefix, per sequence.
    pub fn forward<T: Float>(&self, params: &[T], x: &[T], batch: usize, len: usize, cache: &mut AttentionCache<T>, y: &mut [T]) {
        let (d, h, dh) = (self.dim, self.heads, self.head_dim());
        let n = batch * len;
        cache.qkv.resize(3 * d * n, T::zero());
        cache.probs.resize(batch * h * len * len, T::zero());
        cache.mixed.resize(d * n, T::zero());
        self.qkv.forward(params, x, n, &mut cache.qkv);
        let scale = T::from_f64(1.0 / (dh as f64).sqrt());
        let qkv = &cache.qkv;
        for b in 0..batch {
            for hd in 0..h {
                for t in 0..len {
                    let q = &qkv[(b * len + t) * 3 * d + hd * dh..][..dh];
                    let p = &mut cache.probs[((b * h + hd) * len + t) * len..][..len];
                    let mut max = T::neg_infinity();
                    for s in 0..=t {
                        let k = &qkv[(b * len + s) * 3 * d + d + hd * dh..][..dh];
                        let score = q.iter().zip(k).fold(T::zero(), |a, (&u, &v)| a + u * v) * scale;
                        p[s] = score;
                        if score > max {
                            max = score;
                        }
                    }
                    let mut sum = T::zero();
                    for v in p[..=t].iter_mut() {
                        *v = (*v - max).exp();
                        sum += *v;
                    }
                    for v in p[..=t].iter_mut() {
                        *v /= sum;
                    }
                    p[t + 1..].iter_mut().for_each(|v| *v = T::zero());
                    let o = &mut cache.mixed[(b * len + t) * d + hd * dh..][..dh];
                    o.iter_mut().for_each(|v| *v = T::zero());
                    for s in 0..=t {
                        let vv = &qkv[(b * len + s) * 3 * d + 2 * d + hd * dh..][..dh];
                        for (a, &c) in o.iter_mut().zip(vv) {
                            *a += p[s] * c;
                        }
                    }
                }
            }
        }
        self.proj.forward(params, &cache.mixed, n, y);
    }

    /// Backward pass after `forward` with the same x and cache; accumulates parameter
    /// gradients, writes dx.
    pub fn backward<T: Float>(&self, params: &[T], grads: &mut [T], x: &[T], batch: usize, len: usize, cache: &mut AttentionCache<T>, dy: &[T], dx: &mut [T]) {
        let (d, h, dh) = (self.dim, self.heads, self.head_dim());
        let n = batch * len;
        cache.d_mixed.resize(d * n, T::zero());
        cache.d_qkv.resize(3 * d * n, T::zero());
        self.proj.backward(params, grads, &cache.mixed, dy, n, Some(&mut cache.d_mixed));
        cache.d_qkv.iter_mut().for_each(|v| *v = T::zero());
        let scale = T::from_f64(1.0 / (dh as f64).sqrt());
        let qkv = &cache.qkv;
        let mut dp = vec![T::zero(); len];
        for b in 0..batch {
            for hd in 0..h {
                for t in 0..len {
                    let p = &cache.probs[((b * h + hd) * len + t) * len..][..len];
                    let dout = &cache.d_mixed[(b * len + t) * d + hd * dh..][..dh];
                    // dp[s] = dout . v_s; dv_s += p[s] dout.
                    let mut dot = T::zero();
                    for s in 0..=t {
                        let vbase = (b * len + s) * 3 * d + 2 * d + hd * dh;
                        let vv = &qkv[vbase..vbase + dh];
                        dp[s] = dout.iter().zip(vv).fold(T::zero(), |a, (&u, &w)| a + u * w);
                        dot += p[s] * dp[s];
                        for (g, &u) in cache.d_qkv[vbase..vbase + dh].iter_mut().zip(dout) {
                            *g += p[s] * u;
                        }
                    }
                    // Softmax backward, then the scores' gradients into q_t and k_s.
                    let qbase = (b * len + t) * 3 * d + hd * dh;
                    for s in 0..=t {
                        let ds = p[s] * (dp[s] - dot) * scale;
                        let kbase = (b * len + s) * 3 * d + d + hd * dh;
                        for i in 0..dh {
                            let (qi, ki) = (qkv[qbase + i], qkv[kbase + i]);
                            cache.d_qkv[qbase + i] += ds * ki;
                            cache.d_qkv[kbase + i] += ds * qi;
                        }
                    }
                }
            }
        }
        self.qkv.backward(params, grads, x, &cache.d_qkv, n, Some(dx));
    }

    /// A key/value cache for `batch` sequences of up to `max_len` positions.
    pub fn kv_cache<T: Float>(&self, batch: usize, max_len: usize) -> KvCache<T> {
        KvCache { keys: vec![T::zero(); self.dim * batch * max_len], values: vec![T::zero(); self.dim * batch * max_len], max_len, batch, len: 0 }
    }

    /// One decoding step: x `[d x B]` is each sequence's newest position (at `kv.len`); its
    /// key and value join the cache and y `[d x B]` is its attention output. `scratch` holds
    /// 4 d B values (reused, no allocation once sized).
    pub fn step<T: Float>(&self, params: &[T], x: &[T], kv: &mut KvCache<T>, scratch: &mut Vec<T>, y: &mut [T]) {
        let (d, h, dh) = (self.dim, self.heads, self.head_dim());
        let (batch, t) = (kv.batch, kv.len);
        assert!(t < kv.max_len, "key/value cache full ({} positions)", kv.max_len);
        scratch.resize(4 * d * batch + t + 1, T::zero());
        let (qkv, rest) = scratch.split_at_mut(3 * d * batch);
        let (mixed, probs) = rest.split_at_mut(d * batch);
        self.qkv.forward(params, x, batch, qkv);
        for b in 0..batch {
            let col = &qkv[b * 3 * d..(b + 1) * 3 * d];
            let at = (b * kv.max_len + t) * d;
            kv.keys[at..at + d].copy_from_slice(&col[d..2 * d]);
            kv.values[at..at + d].copy_from_slice(&col[2 * d..3 * d]);
        }
        let scale = T::from_f64(1.0 / (dh as f64).sqrt());
        for b in 0..batch {
            for hd in 0..h {
                let q = &qkv[b * 3 * d + hd * dh..][..dh];
                let mut max = T::neg_infinity();
                for s in 0..=t {
                    let k = &kv.keys[(b * kv.max_len + s) * d + hd * dh..][..dh];
                    probs[s] = q.iter().zip(k).fold(T::zero(), |a, (&u, &v)| a + u * v) * scale;
                    if probs[s] > max {
                        max = probs[s];
                    }
                }
                let mut sum = T::zero();
                for v in probs[..=t].iter_mut() {
                    *v = (*v - max).exp();
                    sum += *v;
                }
                let o = &mut mixed[b * d + hd * dh..][..dh];
                o.iter_mut().for_each(|v| *v = T::zero());
                for s in 0..=t {
                    let w = probs[s] / sum;
                    let vv = &kv.values[(b * kv.max_len + s) * d + hd * dh..][..dh];
                    for (a, &c) in o.iter_mut().zip(vv) {
                        *a += w * c;
                    }
                }
            }
        }
        self.proj.forward(params, mixed, batch, y);
        kv.len += 1;
    }
}
