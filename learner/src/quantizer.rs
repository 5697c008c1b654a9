//! Tokenizers: maps from a planar position (x, y) to a landmark token. [`VqTokenizer`] is
//! QPHIL's: a VQ-VAE over the position with a time-contrastive term, so that landmarks
//! follow the walls. [`GridTokenizer`] is the uniform grid of the paper's ablation. Both sit
//! behind [`Tokenizer`]; [`LandmarkMap`] holds what the policies and the diagnostics need to
//! know about a tokenizer's landmarks on a dataset (centroids, which landmarks the data walks
//! between).
//!
//! The VQ-VAE's loss, per batch of B anchor states a, B positives p (same trajectory,
//! 1 <= |dt| <= delta) and B negatives n (another trajectory, or the same one more than
//! delta steps away), with z = enc(x) the encoder output and e(z) its nearest code:
//!
//!   L = mse(dec(e(z)), x)                                   reconstruction (over a, p, n)
//!     + |sg(z) - e(z)|^2 + commitment |z - sg(e(z))|^2       codebook and commitment
//!     + contrastive * ( |z_a - z_p|^2 + max(0, margin - |z_a - z_n|)^2 )   time contrast
//!
//! with the decoder's gradient passed straight through the quantisation to z. Positions are
//! scaled to [-1, 1] over the dataset's extent. Codes unused for `reseed_every` steps are
//! re-seeded at random encoder outputs of the current batch; how many were is reported.

use qphil_data::dataset::Dataset;
use qphil_data::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::nn::activation::Activation;
use crate::nn::checkpoint::{self, CheckpointError, Tensor};
use crate::nn::loss::mse;
use crate::nn::mlp::{Mlp, MlpCache, MlpConfig};
use crate::nn::{Float, Params};

/// Position -> landmark token.
pub trait Tokenizer {
    /// Tokens are `0..self.tokens()`.
    fn tokens(&self) -> usize;
    fn token(&self, xy: [f64; 2]) -> u32 {
        let mut out = [0];
        self.tokens_of(&[xy], &mut out);
        out[0]
    }
    /// The tokens of many positions at once.
    fn tokens_of(&self, xy: &[[f64; 2]], out: &mut [u32]);
}

/// A uniform grid of `nx x ny` cells over a rectangle; positions outside are clamped to the
/// border cells.
#[derive(Clone, Debug, PartialEq)]
pub struct GridTokenizer {
    pub min: [f64; 2],
    pub max: [f64; 2],
    pub nx: usize,
    pub ny: usize,
}

impl GridTokenizer {
    /// About `count` square-ish cells over the extent of `dataset`'s positions (at least one
    /// cell per axis): `nx x ny` with `nx / ny` close to the extent's aspect ratio.
    pub fn for_dataset(dataset: &Dataset, count: usize) -> Result<GridTokenizer, String> {
        if count == 0 {
            return Err("a grid tokenizer needs at least one token".into());
        }
        let (mut min, mut max) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in dataset.positions() {
            for k in 0..2 {
                min[k] = min[k].min(p[k]);
                max[k] = max[k].max(p[k]);
            }
        }
        if !(min[0].is_finite() && min[1].is_finite()) {
            return Err("the dataset has no positions to span a grid over".into());
        }
        let (w, h) = ((max[0] - min[0]).max(1e-9), (max[1] - min[1]).max(1e-9));
        let nx = ((count as f64 * w / h).sqrt().round() as usize).clamp(1, count);
        let ny = (count / nx).max(1);
        Ok(GridTokenizer { min, max, nx, ny })
    }
}

impl Tokenizer for GridTokenizer {
    fn tokens(&self) -> usize {
        self.nx * self.ny
    }
    fn tokens_of(&self, xy: &[[f64; 2]], out: &mut [u32]) {
        let cell = |v: f64, k: usize, n: usize| -> usize {
            let u = (v - self.min[k]) / (self.max[k] - self.min[k]).max(1e-12);
            ((u * n as f64).floor().max(0.0) as usize).min(n - 1)
        };
        for (p, o) in xy.iter().zip(out.iter_mut()) {
            *o = (cell(p[1], 1, self.ny) * self.nx + cell(p[0], 0, self.nx)) as u32;
        }
    }
}

/// Settings of the VQ-VAE tokenizer (see the module comment for the loss).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VqConfig {
    /// Codebook size K (the most landmarks there can be).
    pub codes: usize,
    pub latent: usize,
    /// Hidden widths of the encoder (the decoder mirrors them).
    pub hidden: Vec<usize>,
    pub commitment: f64,
    /// Weight of the time-contrastive term.
    pub contrastive: f64,
    /// Positives are at most this many steps apart on one trajectory; negatives farther.
    pub delta: usize,
    /// Negatives closer than this in latent space are pushed apart.
    pub margin: f64,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub reseed_every: usize,
    /// Draws per positive (and per negative) before the sampler settles for what it has.
    #[serde(skip_serializing_if = "sample_tries_is_default")]
    pub sample_tries: usize,
}

fn sample_tries_is_default(v: &usize) -> bool {
    crate::config::hide(*v == 8)
}

impl Default for VqConfig {
    /// The component's own defaults: what a checkpoint's settings lacking a newer knob are
    /// read with, and the base of tests. An agent's run defaults are in its file
    /// (`agents/*.rs`: QPHIL's in `QphilConfig::default`).
    fn default() -> Self {
        VqConfig {
            codes: 48,
            latent: 8,
            hidden: vec![128, 128],
            commitment: 0.25,
            contrastive: 10.0,
            delta: 15,
            margin: 1.0,
            steps: 3000,
            batch: 256,
            lr: 1e-3,
            reseed_every: 250,
            sample_tries: 8,
        }
    }
}

/// A trained (or training) VQ-VAE tokenizer.
#[derive(Clone, Debug)]
pub struct VqTokenizer {
    pub config: VqConfig,
    /// The dataset extent the positions are scaled over.
    pub min: [f64; 2],
    pub max: [f64; 2],
    pub encoder: Mlp,
    pub decoder: Mlp,
    /// Offset of the codebook `[latent x codes]` (column k is code k) in `params`.
    pub codebook: usize,
    pub params: Params<f32>,
}

/// The terms of the loss of one batch (means).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VqLosses {
    pub reconstruction: f64,
    pub codebook: f64,
    pub pull: f64,
    pub push: f64,
    pub total: f64,
}

/// One training batch: scaled positions `[2 x 3B]`, anchors then positives then negatives.
pub struct VqBatch<T> {
    pub x: Vec<T>,
    pub pairs: usize,
}

/// A position scaled to [-1, 1] over the extent `min..max`: the VQ-VAE's input.
pub(crate) fn scale_to_extent(p: [f64; 2], min: [f64; 2], max: [f64; 2]) -> [f32; 2] {
    [0, 1].map(|k| (2.0 * (p[k] - min[k]) / (max[k] - min[k]).max(1e-9) - 1.0) as f32)
}

/// Index of the code nearest to `z` in `codebook` `[latent x codes]`.
pub(crate) fn nearest<T: Float>(codebook: &[T], latent: usize, z: &[T]) -> usize {
    let mut best = (0, T::infinity());
    for (k, e) in codebook.chunks_exact(latent).enumerate() {
        let d = e.iter().zip(z).fold(T::zero(), |a, (&u, &v)| a + (u - v) * (u - v));
        if d < best.1 {
            best = (k, d);
        }
    }
    best.0
}

/// The VQ-VAE network: encoder, decoder, codebook in one parameter buffer.
#[derive(Clone, Debug)]
pub struct VqNet {
    pub encoder: Mlp,
    pub decoder: Mlp,
    pub codebook: usize,
    pub latent: usize,
    pub codes: usize,
}

/// Reusable buffers of [`VqNet::loss_and_grad`].
#[derive(Default)]
pub struct VqScratch<T> {
    enc: MlpCache<T>,
    dec: MlpCache<T>,
    z: Vec<T>,
    zq: Vec<T>,
    dz: Vec<T>,
    dzq: Vec<T>,
    dxhat: Vec<T>,
    pub assigned: Vec<usize>,
}

impl VqNet {
    pub fn new<T: Float>(params: &mut Params<T>, config: &VqConfig, rng: &mut Rng) -> VqNet {
        let mut widths = vec![2];
        widths.extend(&config.hidden);
        widths.push(config.latent);
        let encoder =
            Mlp::new(params, MlpConfig { widths: widths.clone(), activation: Activation::Gelu, layer_norm: true }, rng);
        widths.reverse();
        let decoder = Mlp::new(params, MlpConfig { widths, activation: Activation::Gelu, layer_norm: true }, rng);
        let codebook = params.alloc(config.latent * config.codes);
        for v in &mut params.values[codebook..codebook + config.latent * config.codes] {
            *v = T::from_f64(rng.normal());
        }
        VqNet { encoder, decoder, codebook, latent: config.latent, codes: config.codes }
    }

    /// The loss of `batch` and its gradient, accumulated into `params.grads`. The code each
    /// column was assigned is left in `scratch.assigned`.
    pub fn loss_and_grad<T: Float>(
        &self,
        params: &mut Params<T>,
        batch: &VqBatch<T>,
        config: &VqConfig,
        s: &mut VqScratch<T>,
    ) -> VqLosses {
        let (l, k) = (self.latent, self.codes);
        let n = batch.x.len() / 2;
        let b = batch.pairs;
        assert_eq!(n, 3 * b, "a VQ batch holds anchors, positives and negatives");
        let Params { values, grads } = params;
        s.z.clear();
        s.z.extend_from_slice(self.encoder.forward(values, &batch.x, n, &mut s.enc));
        let cb = &values[self.codebook..self.codebook + l * k];
        s.zq.resize(l * n, T::zero());
        s.assigned.resize(n, 0);
        for c in 0..n {
            let j = nearest(cb, l, &s.z[c * l..(c + 1) * l]);
            s.assigned[c] = j;
            s.zq[c * l..(c + 1) * l].copy_from_slice(&cb[j * l..(j + 1) * l]);
        }
        let xhat = self.decoder.forward(values, &s.zq, n, &mut s.dec);
        s.dxhat.resize(2 * n, T::zero());
        let recon = mse(xhat, &batch.x, &mut s.dxhat);
        s.dzq.resize(l * n, T::zero());
        self.decoder.backward(values, grads, &s.zq, n, &mut s.dec, &s.dxhat, Some(&mut s.dzq));
        // Straight through: the decoder's input gradient goes to z.
        s.dz.clear();
        s.dz.extend_from_slice(&s.dzq);
        let inv_n = T::from_f64(1.0 / n as f64);
        let (two, beta) = (T::from_f64(2.0), T::from_f64(config.commitment));
        let mut codebook_loss = T::zero();
        for c in 0..n {
            let j = s.assigned[c];
            for d in 0..l {
                let diff = s.z[c * l + d] - s.zq[c * l + d];
                codebook_loss += diff * diff * inv_n;
                // |sg(z) - e|^2 moves the code; commitment |z - sg(e)|^2 moves z.
                grads[self.codebook + j * l + d] -= two * diff * inv_n;
                s.dz[c * l + d] += beta * two * diff * inv_n;
            }
        }
        let (w, margin, inv_b) =
            (T::from_f64(config.contrastive), T::from_f64(config.margin), T::from_f64(1.0 / b as f64));
        let (mut pull, mut push) = (T::zero(), T::zero());
        for i in 0..b {
            let (a, p, q) = (i, b + i, 2 * b + i);
            for d in 0..l {
                let diff = s.z[a * l + d] - s.z[p * l + d];
                pull += diff * diff * inv_b;
                s.dz[a * l + d] += w * two * diff * inv_b;
                s.dz[p * l + d] -= w * two * diff * inv_b;
            }
            let dist = (0..l).fold(T::zero(), |acc, d| acc + (s.z[a * l + d] - s.z[q * l + d]).powi(2)).sqrt();
            if dist < margin {
                let gap = margin - dist;
                push += gap * gap * inv_b;
                let scale = -w * two * gap * inv_b / dist.max(T::from_f64(1e-12));
                for d in 0..l {
                    let g = scale * (s.z[a * l + d] - s.z[q * l + d]);
                    s.dz[a * l + d] += g;
                    s.dz[q * l + d] -= g;
                }
            }
        }
        self.encoder.backward(values, grads, &batch.x, n, &mut s.enc, &s.dz, None);
        let total = recon + codebook_loss * (T::one() + beta) + w * (pull + push);
        VqLosses {
            reconstruction: recon.to_f64(),
            codebook: codebook_loss.to_f64(),
            pull: pull.to_f64(),
            push: push.to_f64(),
            total: total.to_f64(),
        }
    }
}

impl VqTokenizer {
    /// Positions scaled to [-1, 1] over the training extent, `[2 x n]`.
    fn scaled(&self, xy: &[[f64; 2]]) -> Vec<f32> {
        xy.iter().flat_map(|&p| scale_to_extent(p, self.min, self.max)).collect()
    }

    /// The checkpoint: encoder, decoder and codebook tensors, config and extent in metadata.
    pub fn to_bytes(&self) -> Vec<u8> {
        checkpoint::to_bytes(&self.tensors(), &self.meta())
    }

    /// The named tensors of [`VqTokenizer::to_bytes`].
    pub fn tensors(&self) -> Vec<Tensor> {
        let mut t = self.encoder.tensors(&self.params.values, "tokenizer.encoder");
        t.extend(self.decoder.tensors(&self.params.values, "tokenizer.decoder"));
        t.push(Tensor {
            name: "tokenizer.codebook".into(),
            shape: vec![self.config.codes, self.config.latent],
            data: self.params.values[self.codebook..self.codebook + self.config.codes * self.config.latent].to_vec(),
        });
        t
    }

    /// The metadata of [`VqTokenizer::to_bytes`].
    pub fn meta(&self) -> serde_json::Value {
        serde_json::json!({"kind": "vq", "vq": serde_json::to_value(&self.config).unwrap(), "min": self.min, "max": self.max})
    }

    /// Reads a checkpoint of [`VqTokenizer::to_bytes`], checking every tensor.
    pub fn from_bytes(bytes: &[u8]) -> Result<VqTokenizer, CheckpointError> {
        let (tensors, meta) = checkpoint::from_bytes(bytes)?;
        VqTokenizer::from_parts(tensors, &meta)
    }

    /// From tensors and metadata of [`VqTokenizer::tensors`] and [`VqTokenizer::meta`].
    pub fn from_parts(tensors: Vec<Tensor>, meta: &serde_json::Value) -> Result<VqTokenizer, CheckpointError> {
        let bad = |m: &str| CheckpointError::Config(m.to_string());
        if meta.get("kind").and_then(|k| k.as_str()) != Some("vq") {
            return Err(bad("not a VQ tokenizer checkpoint (metadata kind is not \"vq\")"));
        }
        let config: VqConfig =
            serde_json::from_value(meta["vq"].clone()).map_err(|e| bad(&format!("tokenizer settings: {e}")))?;
        let pair = |k: &str| -> Result<[f64; 2], CheckpointError> {
            serde_json::from_value(meta[k].clone()).map_err(|e| bad(&format!("{k}: {e}")))
        };
        let (min, max) = (pair("min")?, pair("max")?);
        let mut params = Params::<f32>::new();
        let net = VqNet::new(&mut params, &config, &mut Rng::new(0));
        let mut shapes = net.encoder.tensor_shapes("tokenizer.encoder");
        shapes.extend(net.decoder.tensor_shapes("tokenizer.decoder"));
        shapes.push(("tokenizer.codebook".into(), vec![config.codes, config.latent]));
        let map = checkpoint::expect_tensors(tensors, &shapes)?;
        net.encoder.load_tensors(&mut params.values, &map, "tokenizer.encoder");
        net.decoder.load_tensors(&mut params.values, &map, "tokenizer.decoder");
        params.values[net.codebook..net.codebook + config.codes * config.latent]
            .copy_from_slice(&map["tokenizer.codebook"].data);
        Ok(VqTokenizer { config, min, max, encoder: net.encoder, decoder: net.decoder, codebook: net.codebook, params })
    }
}

impl Tokenizer for VqTokenizer {
    fn tokens(&self) -> usize {
        self.config.codes
    }
    fn tokens_of(&self, xy: &[[f64; 2]], out: &mut [u32]) {
        let x = self.scaled(xy);
        let mut cache = MlpCache::default();
        let z = self.encoder.forward(&self.params.values, &x, xy.len(), &mut cache);
        let l = self.config.latent;
        let cb = &self.params.values[self.codebook..self.codebook + l * self.config.codes];
        for (c, o) in out.iter_mut().enumerate().take(xy.len()) {
            *o = nearest(cb, l, &z[c * l..(c + 1) * l]) as u32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_cells_cover_the_extent_and_clamp_outside() {
        let g = GridTokenizer { min: [0.0, 0.0], max: [8.0, 4.0], nx: 4, ny: 2 };
        assert_eq!(g.tokens(), 8);
        assert_eq!(g.token([0.1, 0.1]), 0);
        assert_eq!(g.token([7.9, 0.1]), 3);
        assert_eq!(g.token([0.1, 3.9]), 4);
        assert_eq!(g.token([7.9, 3.9]), 7);
        assert_eq!(g.token([-5.0, 99.0]), 4, "outside: the nearest border cell");
        assert_eq!(g.token([8.0, 4.0]), 7, "the far edge belongs to the last cell");
    }

    /// The VQ-VAE's gradient (straight through the quantisation, stop-gradients in the
    /// codebook and commitment terms) equals the finite-difference gradient, in f64, of the
    /// surrogate that has those semantics at the base point:
    /// recon(dec(e0 + z - z0)) + |z0 - e|^2 + beta |z - e0|^2 + w (pull(z) + push(z)).
    #[test]
    fn vq_gradient_matches_finite_differences() {
        let config = VqConfig {
            codes: 4,
            latent: 3,
            hidden: vec![6],
            commitment: 0.25,
            contrastive: 2.0,
            margin: 3.0,
            ..Default::default()
        };
        let mut rng = Rng::new(11);
        let mut params = Params::<f64>::new();
        let net = VqNet::new(&mut params, &config, &mut rng);
        let b = 3;
        let batch = VqBatch { x: (0..6 * b).map(|_| rng.uniform(-1.0, 1.0)).collect::<Vec<f64>>(), pairs: b };
        let mut s = VqScratch::default();
        params.zero_grad();
        net.loss_and_grad(&mut params, &batch, &config, &mut s);
        let analytic = params.grads.clone();
        let assigned = s.assigned.clone();
        let (l, n) = (config.latent, 3 * b);
        let base = params.values.clone();
        let encode = |v: &[f64]| net.encoder.forward(v, &batch.x, n, &mut MlpCache::default()).to_vec();
        let z0 = encode(&base);
        let e0: Vec<f64> =
            assigned.iter().flat_map(|&j| base[net.codebook + j * l..net.codebook + (j + 1) * l].to_vec()).collect();
        let surrogate = |v: &[f64]| -> f64 {
            let z = encode(v);
            let input: Vec<f64> = (0..l * n).map(|i| e0[i] + z[i] - z0[i]).collect();
            let xhat = net.decoder.forward(v, &input, n, &mut MlpCache::default()).to_vec();
            let mut g = vec![0.0; xhat.len()];
            let mut loss = mse(&xhat, &batch.x, &mut g);
            for c in 0..n {
                let j = assigned[c];
                for d in 0..l {
                    let e = v[net.codebook + j * l + d];
                    loss += (z0[c * l + d] - e).powi(2) / n as f64
                        + config.commitment * (z[c * l + d] - e0[c * l + d]).powi(2) / n as f64;
                }
            }
            for i in 0..b {
                let (a, p, q) = (i, b + i, 2 * b + i);
                let pull: f64 = (0..l).map(|d| (z[a * l + d] - z[p * l + d]).powi(2)).sum();
                let dist: f64 = (0..l).map(|d| (z[a * l + d] - z[q * l + d]).powi(2)).sum::<f64>().sqrt();
                loss += config.contrastive * (pull + (config.margin - dist).max(0.0).powi(2)) / b as f64;
            }
            loss
        };
        let mut worst = 0.0f64;
        for i in 0..base.len() {
            let h = 1e-6;
            let (mut up, mut down) = (base.clone(), base.clone());
            up[i] += h;
            down[i] -= h;
            let numeric = (surrogate(&up) - surrogate(&down)) / (2.0 * h);
            let err = (numeric - analytic[i]).abs() / (numeric.abs() + analytic[i].abs()).max(1e-6);
            worst = worst.max(err);
        }
        assert!(worst < 1e-5, "worst relative error {worst:e}");
    }
}
