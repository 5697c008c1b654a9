//! Tokenizers: maps from a planar position (x, y) to a landmark token. Today the uniform-grid
//! tokenizer of the paper's ablation (a grid of cells over the dataset's extent); the VQ-VAE
//! tokenizer with its time-contrastive loss comes with the learner issue behind the same
//! [`Tokenizer`] trait.

use sim_workers::dataset::Dataset;

/// Position -> landmark token.
pub trait Tokenizer {
    /// Tokens are `0..self.tokens()`.
    fn tokens(&self) -> usize;
    fn token(&self, xy: [f64; 2]) -> u32;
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
    fn token(&self, xy: [f64; 2]) -> u32 {
        let cell = |v: f64, k: usize, n: usize| -> usize {
            let u = (v - self.min[k]) / (self.max[k] - self.min[k]).max(1e-12);
            ((u * n as f64).floor().max(0.0) as usize).min(n - 1)
        };
        (cell(xy[1], 1, self.ny) * self.nx + cell(xy[0], 0, self.nx)) as u32
    }
}

/// Each episode of `dataset` as its collapsed landmark sequence.
pub fn dataset_sequences(dataset: &Dataset, tokenizer: &dyn Tokenizer) -> Vec<Vec<u32>> {
    dataset
        .episodes()
        .into_iter()
        .map(|range| {
            let tokens: Vec<u32> = range.map(|r| {
                let o = dataset.observation(r);
                tokenizer.token([o[0] as f64, o[1] as f64])
            }).collect();
            crate::sequences::collapse(&tokens)
        })
        .collect()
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
}
