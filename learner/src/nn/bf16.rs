//! An inference copy of an MLP with its Linear weights rounded to bfloat16 (8-bit mantissa)
//! and every sum in f32: half the bytes to read per call, so a 512 x 3 MLP (2.2 MB of f32
//! weights, more than this machine's 2 MB L2 per core) fits in L2 and batch-1 latency is no
//! longer bound by L3 bandwidth. Opt-in: outputs differ from the f32 network by about 1e-2
//! relative (the tests bound it); training always uses f32.

use super::activation::Activation;
use super::layer_norm::LayerNorm;
use super::mlp::Mlp;
use super::simd;

/// f32 -> bf16, round to nearest even (finite inputs).
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// bf16 -> f32 (exact).
#[inline(always)]
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

struct Layer {
    inputs: usize,
    outputs: usize,
    /// bf16 weights in panels: for each block of 64 outputs, its `[in x 64]` slice of W
    /// contiguous (input-major), then the remaining `out % 64` rows column-major; so the
    /// kernel reads the weights in one sequential sweep.
    w: Vec<u16>,
    b: Vec<f32>,
}

/// A batch-1 inference copy of an [`Mlp`]; see the module comment.
pub struct MlpBf16 {
    activation: Activation,
    layers: Vec<Layer>,
    norms: Vec<LayerNorm>,
    /// The LayerNorms' gamma and beta (f32), at the offsets of `norms`.
    norm_params: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
}

impl MlpBf16 {
    /// Rounds `mlp`'s weights (in `params`) to bf16; biases and LayerNorm stay f32.
    pub fn new(mlp: &Mlp, params: &[f32]) -> MlpBf16 {
        let layers: Vec<Layer> = mlp
            .linears()
            .iter()
            .map(|l| {
                let w = &params[l.offset..l.offset + l.inputs * l.outputs];
                let b = &params[l.offset + l.inputs * l.outputs..l.offset + l.num_params()];
                Layer { inputs: l.inputs, outputs: l.outputs, w: panels(w, l.inputs, l.outputs), b: b.to_vec() }
            })
            .collect();
        let mut norm_params = Vec::new();
        let norms = mlp
            .norms()
            .iter()
            .map(|n| {
                let offset = norm_params.len();
                norm_params.extend_from_slice(&params[n.offset..n.offset + n.num_params()]);
                LayerNorm { features: n.features, offset, eps: n.eps }
            })
            .collect();
        let widest = mlp.config.widths.iter().copied().max().unwrap_or(0);
        MlpBf16 { activation: mlp.config.activation, layers, norms, norm_params, a: vec![0.0; widest], b: vec![0.0; widest] }
    }

    /// The output for one input; allocates nothing.
    pub fn forward(&mut self, x: &[f32]) -> &[f32] {
        assert_eq!(x.len(), self.layers[0].inputs, "MLP input: expected {} values", self.layers[0].inputs);
        let last = self.layers.len() - 1;
        let MlpBf16 { activation, layers, norms, norm_params, a, b } = self;
        a[..x.len()].copy_from_slice(x);
        for (k, layer) in layers.iter().enumerate() {
            let (n_in, n_out) = (layer.inputs, layer.outputs);
            matvec(&layer.w, &layer.b, &a[..n_in], &mut b[..n_out]);
            if k < last {
                activation.forward(&b[..n_out], &mut a[..n_out]);
                if let Some(norm) = norms.get(k) {
                    norm.forward(norm_params, &a[..n_out], 1, &mut b[..n_out]);
                    a[..n_out].copy_from_slice(&b[..n_out]);
                }
            }
        }
        &b[..layers[last].outputs]
    }
}

const BLOCK: usize = 64;

/// The panel layout of [`Layer::w`] from a column-major f32 `[out x in]` W.
fn panels(w: &[f32], inputs: usize, outputs: usize) -> Vec<u16> {
    let whole = outputs / BLOCK * BLOCK;
    let mut p = Vec::with_capacity(inputs * outputs);
    for r0 in (0..whole).step_by(BLOCK) {
        for j in 0..inputs {
            p.extend(w[j * outputs + r0..j * outputs + r0 + BLOCK].iter().map(|&v| to_bf16(v)));
        }
    }
    for j in 0..inputs {
        p.extend(w[j * outputs + whole..(j + 1) * outputs].iter().map(|&v| to_bf16(v)));
    }
    p
}

/// y = W x + b with W in panels: for each block of 64 outputs (four AVX-512 registers of
/// sums) every input adds its 64 weights, read in one sequential sweep.
fn matvec(w: &[u16], bias: &[f32], x: &[f32], y: &mut [f32]) {
    let (out, n) = (y.len(), x.len());
    simd::dispatch(#[inline(always)] || {
        let whole = out / BLOCK * BLOCK;
        for (r0, panel) in (0..whole).step_by(BLOCK).zip(w.chunks_exact(BLOCK * n)) {
            // Four inputs at a time into four sets of sums: four independent chains of
            // fused multiply-adds (one chain would wait on each FMA's latency).
            let mut acc = [[0.0f32; BLOCK]; 4];
            let quads = n / 4;
            for (xs, cols) in x.chunks_exact(4).zip(panel.chunks_exact(4 * BLOCK)).take(quads) {
                for (k, a) in acc.iter_mut().enumerate() {
                    let col: &[u16; BLOCK] = cols[k * BLOCK..(k + 1) * BLOCK].try_into().unwrap();
                    for l in 0..BLOCK {
                        a[l] = xs[k].mul_add(from_bf16(col[l]), a[l]);
                    }
                }
            }
            for (&xj, col) in x[quads * 4..].iter().zip(panel[quads * 4 * BLOCK..].chunks_exact(BLOCK)) {
                for l in 0..BLOCK {
                    acc[0][l] = xj.mul_add(from_bf16(col[l]), acc[0][l]);
                }
            }
            let b: &[f32; BLOCK] = bias[r0..r0 + BLOCK].try_into().unwrap();
            for l in 0..BLOCK {
                y[r0 + l] = b[l] + ((acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]));
            }
        }
        let rest = out - whole;
        y[whole..].copy_from_slice(&bias[whole..]);
        if rest > 0 {
            for (&xj, col) in x.iter().zip(w[whole * n..].chunks_exact(rest)) {
                for (yi, &wi) in y[whole..].iter_mut().zip(col) {
                    *yi += xj * from_bf16(wi);
                }
            }
        }
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn bf16_rounds_to_nearest() {
        for x in [1.0f32, -2.5, 3.141_592_7, 1e-3, 65504.0] {
            let r = super::from_bf16(super::to_bf16(x));
            assert!(((r - x) / x).abs() <= 1.0 / 256.0, "{x} -> {r}");
        }
        assert_eq!(super::from_bf16(super::to_bf16(1.0 + 1.0 / 512.0)), 1.0, "ties go to even");
    }
}
