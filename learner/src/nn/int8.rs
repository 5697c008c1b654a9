//! An inference copy of an MLP with 8-bit integer weights and inputs, for the lowest batch-1
//! latency: a quarter of f32's bytes (0.56 MB for the 512 x 3 MLP, against 2.2 MB), and on
//! CPUs with AVX512-VNNI each `vpdpbusd` does 64 multiply-adds.
//!
//! The quantisation, symmetric and exact in its sums:
//! - each Linear's weights get one scale per output, `s_w(o) = max_j |W(o, j)| / 127`, and
//!   are rounded to `q_w(o, j)` in [-127, 127];
//! - each layer's input gets one scale per call, `s_x = max_j |x_j| / 127`, and is rounded to
//!   `q_x(j)` in [-127, 127], then stored as `q_x(j) + 128` (the unsigned operand of
//!   `vpdpbusd`);
//! - the sum `S(o) = sum_j (q_x(j) + 128) q_w(o, j)` is exact in i32, and
//!   `y(o) = b(o) + s_x s_w(o) (S(o) - 128 sum_j q_w(o, j))`.
//!
//! Biases, activations and LayerNorms stay f32. Opt-in: outputs differ from the f32
//! network's by a few per cent of their size (the tests bound it); training always uses
//! f32. A non-finite input gives NaN outputs, as the f32 network does.

use super::activation::Activation;
use super::layer_norm::LayerNorm;
use super::mlp::Mlp;
use super::simd;

/// Outputs per weight panel: four 16-lane registers of i32 sums, or one for layers with at
/// most 16 outputs (so an 8-output head reads no padding).
const WIDE: usize = 64;
const NARROW: usize = 16;

/// The panel width for a layer with `outputs` outputs.
fn panel_width(outputs: usize) -> usize {
    if outputs <= NARROW {
        NARROW
    } else {
        WIDE
    }
}

struct Layer {
    inputs: usize,
    outputs: usize,
    /// The weights in [`panels`] layout.
    w: Vec<i8>,
    /// `s_w(o)`, one per output.
    scale: Vec<f32>,
    /// `128 sum_j q_w(o, j)`, one per output: what the input's offset adds to `S(o)`.
    offset: Vec<i32>,
    b: Vec<f32>,
}

/// A batch-1 inference copy of an [`Mlp`] in 8-bit integers; see the module comment.
pub struct MlpInt8 {
    activation: Activation,
    layers: Vec<Layer>,
    norms: Vec<LayerNorm>,
    /// The LayerNorms' gamma and beta (f32), at the offsets of `norms`.
    norm_params: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    /// The current layer's input, `q_x + 128`, padded with 128 (zero) to a multiple of 4.
    xq: Vec<u8>,
    /// The sums `S(o)`.
    sums: Vec<i32>,
}

impl MlpInt8 {
    /// Quantises `mlp`'s Linear weights (in `params`); biases and LayerNorm stay f32.
    pub fn new(mlp: &Mlp, params: &[f32]) -> MlpInt8 {
        let layers: Vec<Layer> = mlp
            .linears()
            .iter()
            .map(|l| {
                // 255 x 127 x inputs must fit in an i32.
                assert!(l.inputs < 60_000, "int8 MLP: {} inputs is too many for i32 sums", l.inputs);
                let w = &params[l.offset..l.offset + l.inputs * l.outputs];
                let b = &params[l.offset + l.inputs * l.outputs..l.offset + l.num_params()];
                let (q, scale) = quantize_weights(w, l.inputs, l.outputs);
                let offset = (0..l.outputs)
                    .map(|o| 128 * (0..l.inputs).map(|j| q[j * l.outputs + o] as i32).sum::<i32>())
                    .collect();
                Layer {
                    inputs: l.inputs,
                    outputs: l.outputs,
                    w: panels(&q, l.inputs, l.outputs, panel_width(l.outputs)),
                    scale,
                    offset,
                    b: b.to_vec(),
                }
            })
            .collect();
        let (norms, norm_params) = mlp.norms_copied(params);
        let widest = mlp.config.widths.iter().copied().max().unwrap_or(0);
        MlpInt8 {
            activation: mlp.config.activation,
            layers,
            norms,
            norm_params,
            a: vec![0.0; widest],
            b: vec![0.0; widest],
            xq: vec![128; widest.div_ceil(4) * 4],
            sums: vec![0; widest.div_ceil(WIDE) * WIDE],
        }
    }

    /// The output for one input; allocates nothing.
    pub fn forward(&mut self, x: &[f32]) -> &[f32] {
        assert_eq!(x.len(), self.layers[0].inputs, "MLP input: expected {} values", self.layers[0].inputs);
        let last = self.layers.len() - 1;
        let out = self.layers[last].outputs;
        if !x.iter().all(|v| v.is_finite()) {
            self.b[..out].fill(f32::NAN);
            return &self.b[..out];
        }
        let MlpInt8 { activation, layers, norms, norm_params, a, b, xq, sums } = self;
        a[..x.len()].copy_from_slice(x);
        // Each layer reads its input from `a`, or from `b` after a LayerNorm, and writes
        // its output to `b`.
        let mut input_in_a = true;
        for (k, layer) in layers.iter().enumerate() {
            let (n_in, n_out, block) = (layer.inputs, layer.outputs, panel_width(layer.outputs));
            let xq = &mut xq[..n_in.div_ceil(4) * 4];
            let s_x = quantize_input(if input_in_a { &a[..n_in] } else { &b[..n_in] }, xq);
            let sums = &mut sums[..n_out.div_ceil(block) * block];
            matvec(&layer.w, xq, block, sums);
            dequantize(layer, s_x, sums, &mut b[..n_out]);
            if k < last {
                activation.forward(&b[..n_out], &mut a[..n_out]);
                input_in_a = true;
                if let Some(norm) = norms.get(k) {
                    norm.forward(norm_params, &a[..n_out], 1, &mut b[..n_out]);
                    input_in_a = false;
                }
            }
        }
        &b[..out]
    }
}

/// `y(o) = b(o) + s_x s_w(o) (S(o) - 128 sum_j q_w(o, j))`.
fn dequantize(layer: &Layer, s_x: f32, sums: &[i32], y: &mut [f32]) {
    simd::dispatch(
        #[inline(always)]
        || {
            for ((((y, &s), &offset), &scale), &b) in
                y.iter_mut().zip(sums).zip(&layer.offset).zip(&layer.scale).zip(&layer.b)
            {
                *y = b + s_x * scale * (s - offset) as f32;
            }
        },
    )
}

/// Rounds `w` (`[inputs x outputs]`, input-major) to i8 with one scale per output; returns
/// the rounded weights (same layout) and the scales.
fn quantize_weights(w: &[f32], inputs: usize, outputs: usize) -> (Vec<i8>, Vec<f32>) {
    let mut scale = vec![0.0f32; outputs];
    for row in w.chunks_exact(outputs) {
        for (s, v) in scale.iter_mut().zip(row) {
            *s = s.max(v.abs());
        }
    }
    for s in &mut scale {
        *s = if *s > 0.0 { *s / 127.0 } else { 1.0 };
    }
    let q = (0..inputs * outputs)
        .map(|i| (w[i] / scale[i % outputs]).round_ties_even().clamp(-127.0, 127.0) as i8)
        .collect();
    (q, scale)
}

/// Writes `round(x / s_x) + 128` into `xq` (its padding stays 128, a zero) and returns `s_x`.
fn quantize_input(x: &[f32], xq: &mut [u8]) -> f32 {
    simd::dispatch(
        #[inline(always)]
        || {
            let mut m = [0.0f32; 16];
            let chunks = x.chunks_exact(16);
            for v in chunks.remainder() {
                m[0] = m[0].max(v.abs());
            }
            for c in chunks {
                for i in 0..16 {
                    m[i] = m[i].max(c[i].abs());
                }
            }
            let m = m.iter().fold(0.0f32, |a, &b| a.max(b));
            let s = if m > 0.0 { m / 127.0 } else { 1.0 };
            let inv = 1.0 / s;
            for (q, v) in xq.iter_mut().zip(x) {
                *q = ((v * inv).round_ties_even().clamp(-127.0, 127.0) as i32 + 128) as u8;
            }
            for q in &mut xq[x.len()..] {
                *q = 128;
            }
            s
        },
    )
}

/// The layout of [`Layer::w`]: panels of `block` outputs (the last padded with zeros); in
/// each, for each quad of inputs (4q .. 4q + 4; past the last input, zeros), the panel's
/// outputs' four weights side by side: `[W(o, 4q), .., W(o, 4q + 3)]` for each o. That is the
/// operand order of `vpdpbusd`, and the kernel reads it in one sweep.
fn panels(q: &[i8], inputs: usize, outputs: usize, block: usize) -> Vec<i8> {
    let quads = inputs.div_ceil(4);
    let mut p = Vec::with_capacity(outputs.div_ceil(block) * quads * 4 * block);
    for r0 in (0..outputs).step_by(block) {
        for quad in 0..quads {
            for o in r0..r0 + block {
                for j in 4 * quad..4 * quad + 4 {
                    p.push(if o < outputs && j < inputs { q[j * outputs + o] } else { 0 });
                }
            }
        }
    }
    p
}

/// `sums(o) = sum_j xq(j) W(o, j)` over the [`panels`] layout of width `block`, for whole
/// panels (`sums` is a multiple of `block` long): `vpdpbusd` where the CPU has AVX512-VNNI,
/// else the same exact sums in portable code.
fn matvec(w: &[i8], xq: &[u8], block: usize, sums: &mut [i32]) {
    assert_eq!(xq.len() % 4, 0, "int8 input: whole quads");
    assert_eq!(w.len(), sums.len() * xq.len(), "int8 panel size");
    assert!(block == WIDE || block == NARROW, "int8 panel width {block}");
    assert_eq!(sums.len() % block, 0, "int8 sums: whole panels");
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512vnni") && std::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has the features (checked above); the lengths are checked above.
        return unsafe {
            if block == WIDE {
                matvec_avx512vnni::<4>(w, xq, sums)
            } else {
                matvec_avx512vnni::<1>(w, xq, sums)
            }
        };
    }
    matvec_portable(w, xq, block, sums)
}

fn matvec_portable(w: &[i8], xq: &[u8], block: usize, sums: &mut [i32]) {
    let quads = xq.len() / 4;
    for (panel, out) in w.chunks_exact(quads * 4 * block).zip(sums.chunks_exact_mut(block)) {
        out.fill(0);
        for (x, wq) in xq.chunks_exact(4).zip(panel.chunks_exact(4 * block)) {
            for (o, wo) in out.iter_mut().zip(wq.chunks_exact(4)) {
                *o += (0..4).map(|i| x[i] as i32 * wo[i] as i32).sum::<i32>();
            }
        }
    }
}

/// The VNNI kernel for panels of `G` registers (16 G outputs): `8 / G` quads at a time, so
/// eight independent chains of sums.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vnni")]
unsafe fn matvec_avx512vnni<const G: usize>(w: &[i8], xq: &[u8], sums: &mut [i32]) {
    use std::arch::x86_64::*;
    let quads = xq.len() / 4;
    let block = 16 * G;
    let step = 8 / G;
    // SAFETY (both closures): callers pass i + 64 <= w.len() and 4 q + 4 <= xq.len().
    let load = |i: usize| unsafe { _mm512_loadu_si512(w.as_ptr().add(i) as *const __m512i) };
    let broadcast =
        |q: usize| _mm512_set1_epi32(i32::from_le_bytes([xq[4 * q], xq[4 * q + 1], xq[4 * q + 2], xq[4 * q + 3]]));
    for (panel, out) in sums.chunks_exact_mut(block).enumerate() {
        let base = panel * quads * 4 * block;
        let mut acc = [_mm512_setzero_si512(); 8];
        let mut q = 0;
        while q + step <= quads {
            for k in 0..step {
                let x = broadcast(q + k);
                for g in 0..G {
                    acc[k * G + g] = _mm512_dpbusd_epi32(acc[k * G + g], x, load(base + (q + k) * 4 * block + g * 64));
                }
            }
            q += step;
        }
        while q < quads {
            let x = broadcast(q);
            for g in 0..G {
                acc[g] = _mm512_dpbusd_epi32(acc[g], x, load(base + q * 4 * block + g * 64));
            }
            q += 1;
        }
        for g in 0..G {
            let mut total = acc[g];
            for k in 1..step {
                total = _mm512_add_epi32(total, acc[k * G + g]);
            }
            // SAFETY: out is 16 G i32s long; 16 g + 16 <= 16 G.
            unsafe { _mm512_storeu_si512(out.as_mut_ptr().add(16 * g) as *mut __m512i, total) };
        }
    }
}

#[cfg(test)]
mod tests {
    /// The AVX512-VNNI kernel and the portable loop give the same exact sums, and both are
    /// the sums of the rounded operands; odd sizes included.
    #[test]
    fn both_kernels_agree_exactly() {
        let mut rng = qphil_data::rng::Rng::new(5);
        for (inputs, outputs) in [(58, 512), (7, 3), (129, 70), (512, 8), (37, 16), (9, 17)] {
            let w: Vec<f32> = (0..inputs * outputs).map(|_| rng.normal() as f32 * 0.1).collect();
            let x: Vec<f32> = (0..inputs).map(|_| rng.normal() as f32).collect();
            let (q, scale) = super::quantize_weights(&w, inputs, outputs);
            for o in 0..outputs {
                let top = (0..inputs).map(|j| q[j * outputs + o].unsigned_abs()).max().unwrap();
                assert_eq!(top, 127, "the largest weight of each output maps to 127");
                for j in 0..inputs {
                    assert!((q[j * outputs + o] as f32 * scale[o] - w[j * outputs + o]).abs() <= 0.5 * scale[o] + 1e-7);
                }
            }
            let block = super::panel_width(outputs);
            let panels = super::panels(&q, inputs, outputs, block);
            let mut xq = vec![0u8; inputs.div_ceil(4) * 4];
            let s_x = super::quantize_input(&x, &mut xq);
            assert!(xq[inputs..].iter().all(|&v| v == 128), "padding is zero");
            for j in 0..inputs {
                assert!(((xq[j] as f32 - 128.0) * s_x - x[j]).abs() <= 0.5 * s_x + 1e-6);
            }
            let n = outputs.div_ceil(block) * block;
            let (mut s1, mut s2) = (vec![0i32; n], vec![0i32; n]);
            super::matvec(&panels, &xq, block, &mut s1);
            super::matvec_portable(&panels, &xq, block, &mut s2);
            assert_eq!(s1, s2, "{inputs}x{outputs}");
            for o in 0..outputs {
                let exact: i32 = (0..inputs).map(|j| xq[j] as i32 * q[j * outputs + o] as i32).sum();
                assert_eq!(s2[o], exact, "{inputs}x{outputs} output {o}");
            }
            assert!(s2[outputs..].iter().all(|&v| v == 0), "padded outputs sum to zero");
        }
    }
}
