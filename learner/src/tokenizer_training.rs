//! Training the VQ-VAE tokenizer (the loss is in `quantizer.rs`'s module comment): each
//! step samples B anchors, a positive for each (same trajectory, 1 <= |dt| <= delta) and a
//! negative (another trajectory, or the same one more than delta steps away); codes start
//! at encoder outputs of random states, and codes unused for `reseed_every` steps are
//! re-seeded at random encoder outputs of the current batch.

use qphil_data::dataset::Dataset;
use qphil_data::episodes::Episodes;
use qphil_data::rng::Rng;

use crate::nn::adam::{Adam, AdamConfig};
use crate::nn::mlp::MlpCache;
use crate::nn::Params;
use crate::quantizer::{scale_to_extent, GridTokenizer, VqBatch, VqConfig, VqLosses, VqNet, VqScratch, VqTokenizer};

/// Progress of [`VqTokenizer::train`], every `report_every` steps and at the end.
#[derive(Clone, Copy, Debug)]
pub struct VqProgress {
    pub step: usize,
    pub losses: VqLosses,
    /// Codes assigned in the steps since the last report.
    pub codes_used: usize,
    /// Codes re-seeded so far.
    pub reseeded: usize,
}

impl VqTokenizer {
    /// Trains a VQ-VAE tokenizer on `dataset`'s positions. Deterministic by `seed`.
    pub fn train(
        dataset: &Dataset,
        config: &VqConfig,
        seed: u64,
        report_every: usize,
        mut progress: impl FnMut(&VqProgress),
    ) -> Result<VqTokenizer, String> {
        if config.codes == 0 || config.latent == 0 || config.batch == 0 {
            return Err("tokenizer: codes, latent and batch must be positive".into());
        }
        let episodes = Episodes::new(dataset);
        if episodes.ranges.is_empty() || dataset.len() < 2 {
            return Err("tokenizer: the dataset has no episodes".into());
        }
        let grid = GridTokenizer::for_dataset(dataset, 1)?;
        let (min, max) = (grid.min, grid.max);
        let mut rng = Rng::new(seed);
        let mut params = Params::<f32>::new();
        let net = VqNet::new(&mut params, config, &mut rng);
        let mut opt = Adam::new(AdamConfig { lr: config.lr, ..Default::default() }, &params);
        let scale = |row: usize| -> [f32; 2] {
            let o = dataset.observation(row);
            scale_to_extent([o[0] as f64, o[1] as f64], min, max)
        };
        let delta = config.delta.max(1) as i64;
        let b = config.batch;
        let mut batch = VqBatch { x: vec![0.0f32; 6 * b], pairs: b };
        let mut scratch = VqScratch::default();
        let mut used = vec![0usize; config.codes];
        let mut window = vec![0usize; config.codes];
        let mut reseeded = 0;
        for step in 0..config.steps {
            for i in 0..b {
                let a = rng.below(dataset.len());
                let range = &episodes.ranges[episodes.of_row[a]];
                let mut p = a;
                for _ in 0..config.sample_tries {
                    let off = rng.below(2 * delta as usize + 1) as i64 - delta;
                    let cand = a as i64 + off;
                    if off != 0 && cand >= range.start as i64 && cand < range.end as i64 {
                        p = cand as usize;
                        break;
                    }
                }
                let mut q = rng.below(dataset.len());
                for _ in 0..config.sample_tries {
                    if episodes.of_row[q] != episodes.of_row[a] || (q as i64 - a as i64).abs() > delta {
                        break;
                    }
                    q = rng.below(dataset.len());
                }
                for (slot, row) in [(i, a), (b + i, p), (2 * b + i, q)] {
                    batch.x[2 * slot..2 * slot + 2].copy_from_slice(&scale(row));
                }
            }
            if step == 0 {
                // Codes start at encoder outputs of random states.
                let z = scratch_z(&net, &params, &batch, 3 * b);
                let l = config.latent;
                for k in 0..config.codes {
                    let c = rng.below(3 * b);
                    params.values[net.codebook + k * l..net.codebook + (k + 1) * l]
                        .copy_from_slice(&z[c * l..(c + 1) * l]);
                }
            }
            params.zero_grad();
            let losses = net.loss_and_grad(&mut params, &batch, config, &mut scratch);
            opt.step(&mut params);
            for &k in &scratch.assigned {
                used[k] += 1;
                window[k] += 1;
            }
            if config.reseed_every > 0 && (step + 1) % config.reseed_every == 0 && step + 1 < config.steps {
                let l = config.latent;
                let zs = scratch_z(&net, &params, &batch, 3 * b);
                for k in 0..config.codes {
                    if window[k] == 0 {
                        let c = rng.below(3 * b);
                        let z = &zs[c * l..(c + 1) * l];
                        let e = &mut params.values[net.codebook + k * l..net.codebook + (k + 1) * l];
                        for (v, &zv) in e.iter_mut().zip(z) {
                            *v = zv + 0.01 * rng.normal() as f32;
                        }
                        reseeded += 1;
                    }
                }
                window.iter_mut().for_each(|w| *w = 0);
            }
            if report_every > 0 && ((step + 1) % report_every == 0 || step + 1 == config.steps) {
                progress(&VqProgress {
                    step: step + 1,
                    losses,
                    codes_used: used.iter().filter(|&&u| u > 0).count(),
                    reseeded,
                });
                used.iter_mut().for_each(|u| *u = 0);
            }
        }
        Ok(VqTokenizer {
            config: config.clone(),
            min,
            max,
            encoder: net.encoder,
            decoder: net.decoder,
            codebook: net.codebook,
            params,
        })
    }
}

/// The encoder output of the batch (for seeding and re-seeding codes).
fn scratch_z(net: &VqNet, params: &Params<f32>, batch: &VqBatch<f32>, n: usize) -> Vec<f32> {
    let mut cache = MlpCache::default();
    net.encoder.forward(&params.values, &batch.x, n, &mut cache).to_vec()
}
