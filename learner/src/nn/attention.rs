//! Token embeddings and causal multi-head self-attention, with a key/value cache for
//! generating one position at a time.
//!
//! Sequences of a batch are laid out as columns `b * T + t` of a `[d x (B T)]` matrix.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use qphil_data::rng::Rng;

use super::fused_attention as fused;
use super::linear::Linear;
use super::{mat, mat_mut, simd, Float, Params};

/// The `rows x cols` block at (`row0`, `col0`) of a column-major buffer of `ld` rows.
fn block<T>(buf: &[T], ld: usize, row0: usize, rows: usize, col0: usize, cols: usize) -> MatRef<'_, T> {
    assert!(row0 + rows <= ld && (col0 + cols) * ld <= buf.len(), "block out of range");
    // SAFETY: in bounds (checked above); the view borrows `buf`.
    unsafe { MatRef::from_raw_parts(buf.as_ptr().add(col0 * ld + row0), rows, cols, 1, ld as isize) }
}

fn block_mut<T>(buf: &mut [T], ld: usize, row0: usize, rows: usize, col0: usize, cols: usize) -> MatMut<'_, T> {
    assert!(row0 + rows <= ld && (col0 + cols) * ld <= buf.len(), "block out of range");
    // SAFETY: in bounds (checked above); the view borrows `buf` mutably.
    unsafe { MatMut::from_raw_parts_mut(buf.as_mut_ptr().add(col0 * ld + row0), rows, cols, 1, ld as isize) }
}

/// Softmax of `v` in place (max-shifted, with the fast exp).
#[inline(always)]
fn softmax_in_place<T: Float>(v: &mut [T]) {
    let max = simd::max(v);
    for x in v.iter_mut() {
        *x = (*x - max).exp_fast();
    }
    let inv = T::one() / simd::sum(v);
    v.iter_mut().for_each(|x| *x *= inv);
}

/// Softmax of each column t of `st` [len x len] over rows 0..=t; rows past t get 0.
#[inline(always)]
fn causal_softmax_columns<T: Float>(st: &mut [T], len: usize) {
    for t in 0..len {
        let col = &mut st[t * len..(t + 1) * len];
        softmax_in_place(&mut col[..=t]);
        col[t + 1..].iter_mut().for_each(|v| *v = T::zero());
    }
}

/// How the per-sequence, per-head products of attention are computed. Both give the same
/// bits (see `fused_attention.rs`); the fused path takes about a quarter off the forward pass
/// of an attention layer and a tenth off its backward pass (BENCHMARKS.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionProducts {
    /// faer's general matrix product on each head's blocks (any type, width and CPU).
    Faer,
    /// The loops of `fused_attention.rs` (f32, AVX-512F, a head width that is a multiple
    /// of 16).
    Fused,
}

impl AttentionProducts {
    /// The fused loops where they run, faer's products otherwise.
    pub fn best<T: Float>(dh: usize) -> AttentionProducts {
        if T::as_f32(&[]).is_some() && fused::available(dh) {
            AttentionProducts::Fused
        } else {
            AttentionProducts::Faer
        }
    }
}

fn f32s<T: Float>(x: &[T]) -> &[f32] {
    T::as_f32(x).expect("fused attention runs in f32 only")
}

fn f32s_mut<T: Float>(x: &mut [T]) -> &mut [f32] {
    T::as_f32_mut(x).expect("fused attention runs in f32 only")
}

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
    /// Attention weights per sequence and head, [len x len] column-major: column t holds
    /// query t's weights over keys s <= t.
    pub probs: Vec<T>,
    pub mixed: Vec<T>,
    d_mixed: Vec<T>,
    d_qkv: Vec<T>,
    d_scores: Vec<T>,
    /// One head's keys (forward) or values (backward), transposed for the fused loops.
    packed: Vec<T>,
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
        assert!(dim.is_multiple_of(heads), "model width {dim} is not a multiple of {heads} heads");
        CausalSelfAttention {
            dim,
            heads,
            qkv: Linear::new(params, dim, 3 * dim, rng),
            proj: Linear::new(params, dim, dim, rng),
        }
    }

    fn head_dim(&self) -> usize {
        self.dim / self.heads
    }

    /// y `[d x (B T)]` = attention of x over its own causal prefix, per sequence.
    pub fn forward<T: Float>(
        &self,
        params: &[T],
        x: &[T],
        batch: usize,
        len: usize,
        cache: &mut AttentionCache<T>,
        y: &mut [T],
    ) {
        self.forward_with(AttentionProducts::best::<T>(self.head_dim()), params, x, batch, len, cache, y);
    }

    /// `forward` through the given products (the tests compare the two).
    pub fn forward_with<T: Float>(
        &self,
        products: AttentionProducts,
        params: &[T],
        x: &[T],
        batch: usize,
        len: usize,
        cache: &mut AttentionCache<T>,
        y: &mut [T],
    ) {
        let (d, h, dh) = (self.dim, self.heads, self.head_dim());
        let n = batch * len;
        cache.qkv.resize(3 * d * n, T::zero());
        cache.probs.resize(batch * h * len * len, T::zero());
        cache.mixed.resize(d * n, T::zero());
        cache.packed.resize(dh * fused::padded(len), T::zero());
        self.qkv.forward(params, x, n, &mut cache.qkv);
        let scale = T::from_f64(1.0 / (dh as f64).sqrt());
        let AttentionCache { qkv, probs, mixed, packed, .. } = cache;
        simd::dispatch(
            #[inline(always)]
            || {
                for b in 0..batch {
                    for hd in 0..h {
                        // Per sequence and head: St = K^T Q (scores, column t over keys s), a causal
                        // softmax down each column, then O = V St.
                        let st = &mut probs[(b * h + hd) * len * len..][..len * len];
                        match products {
                            AttentionProducts::Faer => {
                                let q = block(qkv, 3 * d, hd * dh, dh, b * len, len);
                                let k = block(qkv, 3 * d, d + hd * dh, dh, b * len, len);
                                let v = block(qkv, 3 * d, 2 * d + hd * dh, dh, b * len, len);
                                matmul(mat_mut(st, len, len), Accum::Replace, k.transpose(), q, scale, Par::Seq);
                                causal_softmax_columns(st, len);
                                matmul(
                                    block_mut(mixed, d, hd * dh, dh, b * len, len),
                                    Accum::Replace,
                                    v,
                                    mat(st, len, len),
                                    T::one(),
                                    Par::Seq,
                                );
                            }
                            AttentionProducts::Fused => {
                                let (qkv, st, packed) = (f32s(qkv), f32s_mut(st), f32s_mut(packed));
                                let col = b * len * 3 * d + hd * dh;
                                fused::pack_transposed(&qkv[col + d..], 3 * d, dh, len, packed);
                                fused::scores(packed, &qkv[col..], 3 * d, dh, len, scale.to_f64() as f32, st);
                                fused::softmax_columns(st, len);
                                fused::mix(
                                    &qkv[col + 2 * d..],
                                    3 * d,
                                    st,
                                    dh,
                                    len,
                                    &mut f32s_mut(mixed)[b * len * d + hd * dh..],
                                    d,
                                );
                            }
                        }
                    }
                }
            },
        );
        self.proj.forward(params, &cache.mixed, n, y);
    }

    /// Backward pass after `forward` with the same x and cache; accumulates parameter
    /// gradients, writes dx.
    pub fn backward<T: Float>(
        &self,
        params: &[T],
        grads: &mut [T],
        x: &[T],
        batch: usize,
        len: usize,
        cache: &mut AttentionCache<T>,
        dy: &[T],
        dx: &mut [T],
    ) {
        self.backward_with(AttentionProducts::best::<T>(self.head_dim()), params, grads, x, batch, len, cache, dy, dx);
    }

    /// `backward` through the given products.
    pub fn backward_with<T: Float>(
        &self,
        products: AttentionProducts,
        params: &[T],
        grads: &mut [T],
        x: &[T],
        batch: usize,
        len: usize,
        cache: &mut AttentionCache<T>,
        dy: &[T],
        dx: &mut [T],
    ) {
        let (d, h, dh) = (self.dim, self.heads, self.head_dim());
        let n = batch * len;
        cache.d_mixed.resize(d * n, T::zero());
        cache.d_qkv.resize(3 * d * n, T::zero());
        cache.packed.resize(dh * fused::padded(len), T::zero());
        self.proj.backward(params, grads, &cache.mixed, dy, n, Some(&mut cache.d_mixed));
        let scale = T::from_f64(1.0 / (dh as f64).sqrt());
        let AttentionCache { qkv, probs, d_mixed, d_qkv, d_scores, packed, .. } = cache;
        d_scores.resize(len * len, T::zero());
        simd::dispatch(
            #[inline(always)]
            || {
                for b in 0..batch {
                    for hd in 0..h {
                        let p = &probs[(b * h + hd) * len * len..][..len * len];
                        let col = b * len * 3 * d + hd * dh;
                        let dcol = b * len * d + hd * dh;
                        // dP = V^T dO; dV = dO P^T.
                        match products {
                            AttentionProducts::Faer => {
                                let v = block(qkv, 3 * d, 2 * d + hd * dh, dh, b * len, len);
                                let dout = block(d_mixed, d, hd * dh, dh, b * len, len);
                                matmul(
                                    mat_mut(d_scores, len, len),
                                    Accum::Replace,
                                    v.transpose(),
                                    dout,
                                    T::one(),
                                    Par::Seq,
                                );
                                matmul(
                                    block_mut(d_qkv, 3 * d, 2 * d + hd * dh, dh, b * len, len),
                                    Accum::Replace,
                                    dout,
                                    mat(p, len, len).transpose(),
                                    T::one(),
                                    Par::Seq,
                                );
                            }
                            AttentionProducts::Fused => {
                                let (qkv, dout, packed) = (f32s(qkv), &f32s(d_mixed)[dcol..], f32s_mut(packed));
                                fused::pack_transposed(&qkv[col + 2 * d..], 3 * d, dh, len, packed);
                                fused::scores(packed, dout, d, dh, len, 1.0, f32s_mut(d_scores));
                                fused::mix_transposed(
                                    dout,
                                    d,
                                    f32s(p),
                                    dh,
                                    len,
                                    &mut f32s_mut(d_qkv)[col + 2 * d..],
                                    3 * d,
                                );
                            }
                        }
                        // Softmax backward down each column, scaled: dS = P (dP - sum(P dP)) / sqrt(dh).
                        match products {
                            AttentionProducts::Faer => {
                                for t in 0..len {
                                    let (pc, dc) = (&p[t * len..(t + 1) * len], &mut d_scores[t * len..(t + 1) * len]);
                                    let dot = simd::dot(&pc[..=t], &dc[..=t]);
                                    for s in 0..=t {
                                        dc[s] = pc[s] * (dc[s] - dot) * scale;
                                    }
                                    dc[t + 1..].iter_mut().for_each(|v| *v = T::zero());
                                }
                            }
                            AttentionProducts::Fused => {
                                fused::softmax_backward_columns(f32s(p), f32s_mut(d_scores), len, scale.to_f64() as f32)
                            }
                        }
                        // St = K^T Q: dQ = K dSt, dK = Q dSt^T.
                        match products {
                            AttentionProducts::Faer => {
                                let q = block(qkv, 3 * d, hd * dh, dh, b * len, len);
                                let k = block(qkv, 3 * d, d + hd * dh, dh, b * len, len);
                                matmul(
                                    block_mut(d_qkv, 3 * d, hd * dh, dh, b * len, len),
                                    Accum::Replace,
                                    k,
                                    mat(d_scores, len, len),
                                    T::one(),
                                    Par::Seq,
                                );
                                matmul(
                                    block_mut(d_qkv, 3 * d, d + hd * dh, dh, b * len, len),
                                    Accum::Replace,
                                    q,
                                    mat(d_scores, len, len).transpose(),
                                    T::one(),
                                    Par::Seq,
                                );
                            }
                            AttentionProducts::Fused => {
                                let (qkv, ds, d_qkv) = (f32s(qkv), f32s(d_scores), f32s_mut(d_qkv));
                                fused::mix(&qkv[col + d..], 3 * d, ds, dh, len, &mut d_qkv[col..], 3 * d);
                                fused::mix_transposed(&qkv[col..], 3 * d, ds, dh, len, &mut d_qkv[col + d..], 3 * d);
                            }
                        }
                    }
                }
            },
        );
        self.qkv.backward(params, grads, x, &cache.d_qkv, n, Some(dx));
    }

    /// A key/value cache for `batch` sequences of up to `max_len` positions.
    pub fn kv_cache<T: Float>(&self, batch: usize, max_len: usize) -> KvCache<T> {
        KvCache {
            keys: vec![T::zero(); self.dim * batch * max_len],
            values: vec![T::zero(); self.dim * batch * max_len],
            max_len,
            batch,
            len: 0,
        }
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
                for s in 0..=t {
                    let k = &kv.keys[(b * kv.max_len + s) * d + hd * dh..][..dh];
                    probs[s] = q.iter().zip(k).fold(T::zero(), |a, (&u, &v)| a + u * v) * scale;
                }
                softmax_in_place(&mut probs[..=t]);
                let o = &mut mixed[b * d + hd * dh..][..dh];
                o.iter_mut().for_each(|v| *v = T::zero());
                for s in 0..=t {
                    let w = probs[s];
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
