//! An inference copy of an MLP with its Linear weights and each layer's input rounded to
//! bfloat16 (8-bit mantissa) and every sum in f32: half the bytes to read per call, so a
//! 512 x 3 MLP (2.2 MB of f32 weights, more than this machine's 2 MB L2 per core) fits in L2,
//! and on CPUs with AVX512-BF16 each `vdpbf16ps` does 32 multiply-adds with no unpacking.
//! Opt-in: outputs differ from the f32 network by about 1e-2 relative (the tests bound it);
//! training always uses f32.

use super::activation::Activation;
use super::layer_norm::LayerNorm;
use super::mlp::Mlp;
use super::simd;

/// f32 -> bf16, round to nearest even (finite inputs).
#[inline(always)]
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
    /// The current layer's input as bf16 pairs.
    xp: Vec<u32>,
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
        let (norms, norm_params) = mlp.norms_copied(params);
        let widest = mlp.config.widths.iter().copied().max().unwrap_or(0);
        MlpBf16 {
            activation: mlp.config.activation,
            layers,
            norms,
            norm_params,
            a: vec![0.0; widest],
            b: vec![0.0; widest],
            xp: vec![0; widest.div_ceil(2)],
        }
    }

    /// The output for one input; allocates nothing.
    pub fn forward(&mut self, x: &[f32]) -> &[f32] {
        assert_eq!(x.len(), self.layers[0].inputs, "MLP input: expected {} values", self.layers[0].inputs);
        let last = self.layers.len() - 1;
        let MlpBf16 { activation, layers, norms, norm_params, a, b, xp } = self;
        a[..x.len()].copy_from_slice(x);
        for (k, layer) in layers.iter().enumerate() {
            let (n_in, n_out) = (layer.inputs, layer.outputs);
            let xp = &mut xp[..n_in.div_ceil(2)];
            pair_inputs(&a[..n_in], xp);
            matvec(&layer.w, &layer.b, xp, &mut b[..n_out]);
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

/// The layout of [`Layer::w`]: panels of 64 outputs (the last padded with zeros); in each,
/// for each pair of inputs (2p, 2p + 1; an odd last input pairs with a zero), the 64
/// outputs' two weights side by side: `[W(o, 2p), W(o, 2p + 1)]` for o = 0..64. That is the
/// operand order of AVX512-BF16's `vdpbf16ps`, and the kernel reads it in one sweep.
fn panels(w: &[f32], inputs: usize, outputs: usize) -> Vec<u16> {
    let pairs = inputs.div_ceil(2);
    let mut p = Vec::with_capacity(outputs.div_ceil(BLOCK) * pairs * 2 * BLOCK);
    for r0 in (0..outputs).step_by(BLOCK) {
        for pair in 0..pairs {
            for o in r0..r0 + BLOCK {
                for j in [2 * pair, 2 * pair + 1] {
                    p.push(if o < outputs && j < inputs { to_bf16(w[j * outputs + o]) } else { 0 });
                }
            }
        }
    }
    p
}

/// Packs x into bf16 pairs: low half x[2p], high half x[2p + 1].
fn pair_inputs(x: &[f32], xp: &mut [u32]) {
    simd::dispatch(
        #[inline(always)]
        || {
            for (v, pair) in xp.iter_mut().zip(x.chunks_exact(2)) {
                *v = to_bf16(pair[0]) as u32 | ((to_bf16(pair[1]) as u32) << 16);
            }
            if x.len() % 2 == 1 {
                xp[x.len() / 2] = to_bf16(x[x.len() - 1]) as u32;
            }
        },
    )
}

/// y = W x + b over the [`panels`] layout with x in bf16 pairs `xp`: `vdpbf16ps` (two
/// products per f32 lane, no unpacking) where the CPU has AVX512-BF16, else the same sums
/// in portable code.
fn matvec(w: &[u16], bias: &[f32], xp: &[u32], y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512bf16") && std::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has the features (checked above); lengths are checked inside.
        return unsafe { matvec_avx512bf16(w, bias, xp, y) };
    }
    matvec_portable(w, bias, xp, y)
}

fn matvec_portable(w: &[u16], bias: &[f32], xp: &[u32], y: &mut [f32]) {
    let pairs = xp.len();
    simd::dispatch(
        #[inline(always)]
        || {
            for (r0, panel) in (0..y.len()).step_by(BLOCK).zip(w.chunks_exact(pairs * 2 * BLOCK)) {
                let mut acc = [0.0f32; BLOCK];
                for (&xv, wp) in xp.iter().zip(panel.chunks_exact(2 * BLOCK)) {
                    let (x0, x1) = (from_bf16(xv as u16), from_bf16((xv >> 16) as u16));
                    let wp: &[u16; 2 * BLOCK] = wp.try_into().unwrap();
                    for o in 0..BLOCK {
                        acc[o] += from_bf16(wp[2 * o]) * x0 + from_bf16(wp[2 * o + 1]) * x1;
                    }
                }
                let n = BLOCK.min(y.len() - r0);
                for o in 0..n {
                    y[r0 + o] = bias[r0 + o] + acc[o];
                }
            }
        },
    )
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn matvec_avx512bf16(w: &[u16], bias: &[f32], xp: &[u32], y: &mut [f32]) {
    use std::arch::x86_64::*;
    let pairs = xp.len();
    let out = y.len();
    assert_eq!(w.len(), out.div_ceil(BLOCK) * pairs * 2 * BLOCK, "bf16 panel size");
    let load = |i: usize| -> __m512bh {
        // SAFETY: i + 32 <= w.len(): each panel holds pairs x 128 values, read 32 at a time.
        unsafe { std::mem::transmute::<__m512, __m512bh>(_mm512_loadu_ps(w.as_ptr().add(i) as *const f32)) }
    };
    let broadcast =
        |v: u32| -> __m512bh { unsafe { std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(v as i32)) } };
    for (panel, r0) in (0..out).step_by(BLOCK).enumerate() {
        let base = panel * pairs * 2 * BLOCK;
        // Two pairs at a time into two sets of four registers: eight independent chains.
        let mut acc = [_mm512_setzero_ps(); 8];
        let mut p = 0;
        while p + 2 <= pairs {
            let (x0, x1) = (broadcast(xp[p]), broadcast(xp[p + 1]));
            for g in 0..4 {
                acc[g] = _mm512_dpbf16_ps(acc[g], load(base + p * 2 * BLOCK + g * 32), x0);
                acc[4 + g] = _mm512_dpbf16_ps(acc[4 + g], load(base + (p + 1) * 2 * BLOCK + g * 32), x1);
            }
            p += 2;
        }
        if p < pairs {
            let x0 = broadcast(xp[p]);
            for g in 0..4 {
                acc[g] = _mm512_dpbf16_ps(acc[g], load(base + p * 2 * BLOCK + g * 32), x0);
            }
        }
        let mut sums = [0.0f32; BLOCK];
        for g in 0..4 {
            _mm512_storeu_ps(sums.as_mut_ptr().add(16 * g), _mm512_add_ps(acc[g], acc[4 + g]));
        }
        let n = BLOCK.min(out - r0);
        for o in 0..n {
            y[r0 + o] = bias[r0 + o] + sums[o];
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn bf16_rounds_to_nearest() {
        for x in [1.0f32, -2.5, std::f32::consts::PI, 1e-3, 65504.0] {
            let r = super::from_bf16(super::to_bf16(x));
            assert!(((r - x) / x).abs() <= 1.0 / 256.0, "{x} -> {r}");
        }
        assert_eq!(super::from_bf16(super::to_bf16(1.0 + 1.0 / 512.0)), 1.0, "ties go to even");
    }

    /// The AVX512-BF16 kernel and the portable loop compute the same sums (up to the order
    /// of f32 additions), odd sizes included.
    #[test]
    fn both_kernels_agree() {
        let mut rng = qphil_data::rng::Rng::new(5);
        for (inputs, outputs) in [(58, 512), (7, 3), (129, 70)] {
            let w: Vec<f32> = (0..inputs * outputs).map(|_| rng.normal() as f32 * 0.1).collect();
            let b: Vec<f32> = (0..outputs).map(|_| rng.normal() as f32).collect();
            let x: Vec<f32> = (0..inputs).map(|_| rng.normal() as f32).collect();
            let panels = super::panels(&w, inputs, outputs);
            let mut xp = vec![0u32; inputs.div_ceil(2)];
            super::pair_inputs(&x, &mut xp);
            let (mut y1, mut y2) = (vec![0.0f32; outputs], vec![0.0f32; outputs]);
            super::matvec(&panels, &b, &xp, &mut y1);
            super::matvec_portable(&panels, &b, &xp, &mut y2);
            for (a, c) in y1.iter().zip(&y2) {
                assert!((a - c).abs() <= 1e-4 * (1.0 + c.abs()), "{inputs}x{outputs}: {a} vs {c}");
            }
            // And both are W x + b with the rounded operands.
            for o in 0..outputs {
                let exact: f32 = b[o]
                    + (0..inputs)
                        .map(|j| {
                            super::from_bf16(super::to_bf16(w[j * outputs + o]))
                                * super::from_bf16(super::to_bf16(x[j]))
                        })
                        .sum::<f32>();
                assert!(
                    (y2[o] - exact).abs() <= 1e-4 * (1.0 + exact.abs()),
                    "{inputs}x{outputs} output {o}: {} vs {exact}",
                    y2[o]
                );
            }
        }
    }
}
