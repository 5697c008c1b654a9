//! A small GPT: token and position embeddings, pre-norm blocks
//! (x += attn(LN(x)); x += MLP(LN(x)) with a 4x GELU MLP), a final LayerNorm, an output head.
//! Trained by teacher forcing over whole sequences; generates one position at a time with a
//! key/value cache per block.

use qphil_data::rng::Rng;

use super::activation::{gelu_backward_from_tanh, gelu_forward_with_bias, Activation};
use super::attention::{AttentionCache, CausalSelfAttention, Embedding, KvCache};
use super::layer_norm::LayerNorm;
use super::linear::Linear;
use super::{Float, Params};

#[derive(Clone, Debug, PartialEq)]
pub struct GptConfig {
    pub vocab: usize,
    pub context: usize,
    pub dim: usize,
    pub heads: usize,
    pub layers: usize,
}

#[derive(Clone, Debug, PartialEq)]
struct Block {
    ln1: LayerNorm,
    attn: CausalSelfAttention,
    ln2: LayerNorm,
    fc: Linear,
    out: Linear,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Gpt {
    pub config: GptConfig,
    tok: Embedding,
    pos: Embedding,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    head: Linear,
}

#[derive(Clone, Debug, Default)]
struct BlockCache<T> {
    x_in: Vec<T>,
    ln1: Vec<T>,
    attn: AttentionCache<T>,
    attn_out: Vec<T>,
    x_mid: Vec<T>,
    ln2: Vec<T>,
    fc_pre: Vec<T>,
    fc_act: Vec<T>,
    /// tanh inside GELU, kept for its backward pass.
    fc_tanh: Vec<T>,
    mlp_out: Vec<T>,
}

/// Buffers of one training forward pass (kept for backward; reused between calls).
#[derive(Clone, Debug, Default)]
pub struct GptCache<T> {
    blocks: Vec<BlockCache<T>>,
    x_final: Vec<T>,
    ln_f: Vec<T>,
    pub logits: Vec<T>,
    g1: Vec<T>,
    g2: Vec<T>,
    g3: Vec<T>,
}

/// Decoding state: one key/value cache per block and scratch buffers.
#[derive(Clone, Debug)]
pub struct GptDecoder<T> {
    kv: Vec<KvCache<T>>,
    x: Vec<T>,
    h: Vec<T>,
    a: Vec<T>,
    f: Vec<T>,
    scratch: Vec<T>,
    pub logits: Vec<T>,
}

impl Gpt {
    pub fn new<T: Float>(params: &mut Params<T>, config: GptConfig, rng: &mut Rng) -> Gpt {
        let d = config.dim;
        let tok = Embedding::new(params, config.vocab, d, rng);
        let pos = Embedding::new(params, config.context, d, rng);
        let blocks = (0..config.layers)
            .map(|_| Block {
                ln1: LayerNorm::new(params, d),
                attn: CausalSelfAttention::new(params, d, config.heads, rng),
                ln2: LayerNorm::new(params, d),
                fc: Linear::new(params, d, 4 * d, rng),
                out: Linear::new(params, 4 * d, d, rng),
            })
            .collect();
        let ln_f = LayerNorm::new(params, d);
        let head = Linear::new(params, d, config.vocab, rng);
        Gpt { config, tok, pos, blocks, ln_f, head }
    }

    /// Logits `[vocab x (B T)]` for `tokens` (B sequences of T, row-major: `tokens[b * T + t]`),
    /// position t predicting token t + 1.
    pub fn forward<'c, T: Float>(
        &self,
        params: &[T],
        tokens: &[usize],
        batch: usize,
        len: usize,
        cache: &'c mut GptCache<T>,
    ) -> &'c [T] {
        assert!(len <= self.config.context, "sequence of {len} longer than the context {}", self.config.context);
        assert_eq!(tokens.len(), batch * len, "tokens: expected {batch} x {len}");
        let (d, n) = (self.config.dim, batch * len);
        cache.blocks.resize_with(self.blocks.len(), Default::default);
        let mut x = std::mem::take(&mut cache.x_final);
        x.resize(d * n, T::zero());
        for b in 0..batch {
            for t in 0..len {
                let col = &mut x[(b * len + t) * d..][..d];
                for ((c, &e), &p) in
                    col.iter_mut().zip(self.tok.row(params, tokens[b * len + t])).zip(self.pos.row(params, t))
                {
                    *c = e + p;
                }
            }
        }
        for (blk, bc) in self.blocks.iter().zip(cache.blocks.iter_mut()) {
            for v in [&mut bc.ln1, &mut bc.attn_out, &mut bc.x_mid, &mut bc.ln2, &mut bc.mlp_out] {
                v.resize(d * n, T::zero());
            }
            for v in [&mut bc.fc_pre, &mut bc.fc_act, &mut bc.fc_tanh] {
                v.resize(4 * d * n, T::zero());
            }
            bc.x_in.clear();
            bc.x_in.extend_from_slice(&x);
            blk.ln1.forward(params, &bc.x_in, n, &mut bc.ln1);
            blk.attn.forward(params, &bc.ln1, batch, len, &mut bc.attn, &mut bc.attn_out);
            for ((m, &a), &b) in bc.x_mid.iter_mut().zip(&bc.x_in).zip(&bc.attn_out) {
                *m = a + b;
            }
            blk.ln2.forward(params, &bc.x_mid, n, &mut bc.ln2);
            blk.fc.forward_without_bias(params, &bc.ln2, n, &mut bc.fc_pre);
            gelu_forward_with_bias(&mut bc.fc_pre, blk.fc.bias(params), &mut bc.fc_act, &mut bc.fc_tanh);
            blk.out.forward(params, &bc.fc_act, n, &mut bc.mlp_out);
            for ((o, &a), &b) in x.iter_mut().zip(&bc.x_mid).zip(&bc.mlp_out) {
                *o = a + b;
            }
        }
        cache.x_final = x;
        cache.ln_f.resize(d * n, T::zero());
        self.ln_f.forward(params, &cache.x_final, n, &mut cache.ln_f);
        cache.logits.resize(self.config.vocab * n, T::zero());
        self.head.forward(params, &cache.ln_f, n, &mut cache.logits);
        &cache.logits
    }

    /// Backward pass after `forward` with the same tokens: accumulates parameter gradients.
    pub fn backward<T: Float>(
        &self,
        params: &[T],
        grads: &mut [T],
        tokens: &[usize],
        batch: usize,
        len: usize,
        cache: &mut GptCache<T>,
        dlogits: &[T],
    ) {
        let (d, n) = (self.config.dim, batch * len);
        let GptCache { blocks, x_final, ln_f, g1, g2, g3, .. } = cache;
        for g in [&mut *g1, &mut *g2] {
            g.resize(d * n, T::zero());
        }
        g3.resize(4 * d * n, T::zero());
        // g1: d(ln_f output) -> d(x_final).
        self.head.backward(params, grads, ln_f, dlogits, n, Some(&mut g2[..]));
        self.ln_f.backward(params, grads, x_final, &g2[..], n, &mut g1[..]);
        // g1 holds d(x) at the top of each block, walking down.
        for (blk, bc) in self.blocks.iter().zip(blocks.iter_mut()).rev() {
            // x_out = x_mid + mlp(ln2(x_mid))
            blk.out.backward(params, grads, &bc.fc_act, &g1[..], n, Some(&mut g3[..]));
            let mut d_pre = std::mem::take(&mut bc.fc_act);
            gelu_backward_from_tanh(&bc.fc_pre, &bc.fc_tanh, &g3[..], &mut d_pre);
            blk.fc.backward(params, grads, &bc.ln2, &d_pre, n, Some(&mut g2[..]));
            bc.fc_act = d_pre; // contents are scratch now; the buffer is kept for reuse
            let mut d_mid = std::mem::take(&mut bc.mlp_out);
            blk.ln2.backward(params, grads, &bc.x_mid, &g2[..], n, &mut d_mid);
            for (m, &g) in d_mid.iter_mut().zip(g1.iter()) {
                *m += g;
            }
            // x_mid = x_in + attn(ln1(x_in))
            blk.attn.backward(params, grads, &bc.ln1, batch, len, &mut bc.attn, &d_mid, &mut g2[..]);
            blk.ln1.backward(params, grads, &bc.x_in, &g2[..], n, &mut g1[..]);
            for (a, &m) in g1.iter_mut().zip(&d_mid) {
                *a += m;
            }
            bc.mlp_out = d_mid;
        }
        for b in 0..batch {
            for t in 0..len {
                let g = &g1[(b * len + t) * d..][..d];
                self.tok.accumulate(grads, tokens[b * len + t], g);
                self.pos.accumulate(grads, t, g);
            }
        }
    }

    /// A decoder for `batch` sequences (empty; feed positions with `step`).
    pub fn decoder<T: Float>(&self, batch: usize) -> GptDecoder<T> {
        let d = self.config.dim;
        GptDecoder {
            kv: self.blocks.iter().map(|b| b.attn.kv_cache(batch, self.config.context)).collect(),
            x: vec![T::zero(); d * batch],
            h: vec![T::zero(); d * batch],
            a: vec![T::zero(); d * batch],
            f: vec![T::zero(); 4 * d * batch],
            scratch: Vec::with_capacity(4 * d * batch + self.config.context),
            logits: vec![T::zero(); self.config.vocab * batch],
        }
    }

    /// Feeds each sequence's next token (at the decoder's current position) and returns the
    /// logits `[vocab x B]` for the position after it. Allocates nothing once warmed up.
    pub fn step<'d, T: Float>(&self, params: &[T], tokens: &[usize], dec: &'d mut GptDecoder<T>) -> &'d [T] {
        let d = self.config.dim;
        let batch = tokens.len();
        let t = dec.kv[0].len;
        assert!(t < self.config.context, "decoder past the context of {}", self.config.context);
        for (b, &tok) in tokens.iter().enumerate() {
            for ((c, &e), &p) in
                dec.x[b * d..(b + 1) * d].iter_mut().zip(self.tok.row(params, tok)).zip(self.pos.row(params, t))
            {
                *c = e + p;
            }
        }
        let mut f2 = std::mem::take(&mut dec.f);
        for (blk, kv) in self.blocks.iter().zip(dec.kv.iter_mut()) {
            blk.ln1.forward(params, &dec.x, batch, &mut dec.h);
            blk.attn.step(params, &dec.h, kv, &mut dec.scratch, &mut dec.a);
            for (x, &a) in dec.x.iter_mut().zip(&dec.a) {
                *x += a;
            }
            blk.ln2.forward(params, &dec.x, batch, &mut dec.h);
            blk.fc.forward(params, &dec.h, batch, &mut f2);
            // GELU in place through the scratch buffer.
            dec.scratch.resize(dec.scratch.len().max(f2.len()), T::zero());
            Activation::Gelu.forward(&f2, &mut dec.scratch[..f2.len()]);
            blk.out.forward(params, &dec.scratch[..f2.len()], batch, &mut dec.a);
            for (x, &a) in dec.x.iter_mut().zip(&dec.a) {
                *x += a;
            }
        }
        dec.f = f2;
        self.ln_f.forward(params, &dec.x, batch, &mut dec.h);
        self.head.forward(params, &dec.h, batch, &mut dec.logits);
        &dec.logits
    }
}

/// Checkpoint names: `PREFIX.tok.weight` [vocab, d] and `PREFIX.pos.weight` [context, d]
/// (one row per token or position, PyTorch's `nn.Embedding` layout: the flat buffer's
/// columns), `PREFIX.blocks.I.{ln1, attn.qkv, attn.proj, ln2, fc, out}`, `PREFIX.ln_f`,
/// `PREFIX.head`, with the Linear and LayerNorm layouts.
/// Named layers of one kind, for checkpoints.
type Named<'a, L> = Vec<(String, &'a L)>;

impl Gpt {
    fn parts(&self, prefix: &str) -> (Named<'_, Linear>, Named<'_, LayerNorm>) {
        let mut lin = Vec::new();
        let mut ln = Vec::new();
        for (i, b) in self.blocks.iter().enumerate() {
            let p = format!("{prefix}.blocks.{i}");
            ln.push((format!("{p}.ln1"), &b.ln1));
            lin.push((format!("{p}.attn.qkv"), &b.attn.qkv));
            lin.push((format!("{p}.attn.proj"), &b.attn.proj));
            ln.push((format!("{p}.ln2"), &b.ln2));
            lin.push((format!("{p}.fc"), &b.fc));
            lin.push((format!("{p}.out"), &b.out));
        }
        ln.push((format!("{prefix}.ln_f"), &self.ln_f));
        lin.push((format!("{prefix}.head"), &self.head));
        (lin, ln)
    }

    pub fn tensor_shapes(&self, prefix: &str) -> Vec<(String, Vec<usize>)> {
        let d = self.config.dim;
        let mut v = vec![
            (format!("{prefix}.tok.weight"), vec![self.config.vocab, d]),
            (format!("{prefix}.pos.weight"), vec![self.config.context, d]),
        ];
        let (lin, ln) = self.parts(prefix);
        v.extend(lin.iter().flat_map(|(n, l)| l.tensor_shapes(n)));
        v.extend(ln.iter().flat_map(|(n, l)| l.tensor_shapes(n)));
        v
    }

    pub fn tensors(&self, params: &[f32], prefix: &str) -> Vec<super::checkpoint::Tensor> {
        let d = self.config.dim;
        let emb = |e: &Embedding, name: &str| super::checkpoint::Tensor {
            name: name.into(),
            shape: vec![e.vocab, d],
            data: params[e.offset..e.offset + e.vocab * d].to_vec(),
        };
        let mut v =
            vec![emb(&self.tok, &format!("{prefix}.tok.weight")), emb(&self.pos, &format!("{prefix}.pos.weight"))];
        let (lin, ln) = self.parts(prefix);
        v.extend(lin.iter().flat_map(|(n, l)| l.tensors(params, n)));
        v.extend(ln.iter().flat_map(|(n, l)| l.tensors(params, n)));
        v
    }

    pub fn load_tensors(
        &self,
        params: &mut [f32],
        tensors: &std::collections::BTreeMap<String, super::checkpoint::Tensor>,
        prefix: &str,
    ) {
        let d = self.config.dim;
        for (e, name) in [(&self.tok, format!("{prefix}.tok.weight")), (&self.pos, format!("{prefix}.pos.weight"))] {
            params[e.offset..e.offset + e.vocab * d].copy_from_slice(&tensors[&name].data);
        }
        let (lin, ln) = self.parts(prefix);
        for (n, l) in lin {
            l.load(params, tensors, &n);
        }
        for (n, l) in ln {
            l.load(params, tensors, &n);
        }
    }
}
