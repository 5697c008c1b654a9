//! Multi-layer perceptron: Linear -> activation -> [LayerNorm] for each hidden layer, then a
//! final Linear (OGBench's `MLP` layout, and the PyTorch peer's).

use qphil_data::rng::Rng;

use super::activation::{gelu_column, gelu_grad_column, Activation};
use super::layer_norm::LayerNorm;
use super::linear::Linear;
use super::{Float, Params};

/// The MLP's shape and options.
#[derive(Clone, Debug, PartialEq)]
pub struct MlpConfig {
    /// Input, hidden..., output widths.
    pub widths: Vec<usize>,
    pub activation: Activation,
    pub layer_norm: bool,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub config: MlpConfig,
    linears: Vec<Linear>,
    norms: Vec<LayerNorm>,
}

/// Per-batch buffers of one MLP: kept between calls, so forward and backward allocate
/// nothing once they have seen the batch size.
#[derive(Clone, Debug, Default)]
pub struct MlpCache<T> {
    batch: usize,
    /// The widths and activation of the MLP the buffers were sized for (a cache may serve
    /// several MLPs); `tanh` has a buffer per hidden layer exactly when that is GELU.
    widths: Vec<usize>,
    activation: Option<Activation>,
    /// Whether the buffers hold a training forward pass (what backward needs); an
    /// inference pass ([`Mlp::forward_inference`]) keeps only the layer outputs.
    trained: bool,
    /// Per hidden layer: linear output, activation output, normalised output (with LayerNorm),
    /// and GELU's tanh (kept for the backward pass; empty for ReLU).
    pre: Vec<Vec<T>>,
    tanh: Vec<Vec<T>>,
    normed: Vec<Vec<T>>,
    act: Vec<Vec<T>>,
    out: Vec<T>,
    grad_a: Vec<T>,
    grad_b: Vec<T>,
    /// LayerNorm parameter gradients that [`Mlp::input_gradient`] computes and drops.
    dropped: Vec<T>,
}

impl Mlp {
    pub fn new<T: Float>(params: &mut Params<T>, config: MlpConfig, rng: &mut Rng) -> Mlp {
        assert!(config.widths.len() >= 2, "an MLP needs input and output widths");
        let mut linears = Vec::new();
        let mut norms = Vec::new();
        for (k, w) in config.widths.windows(2).enumerate() {
            linears.push(Linear::new(params, w[0], w[1], rng));
            if config.layer_norm && k + 2 < config.widths.len() {
                norms.push(LayerNorm::new(params, w[1]));
            }
        }
        Mlp { config, linears, norms }
    }

    pub fn inputs(&self) -> usize {
        self.config.widths[0]
    }
    pub fn outputs(&self) -> usize {
        *self.config.widths.last().unwrap()
    }
    pub fn num_params(&self) -> usize {
        self.linears.iter().map(Linear::num_params).sum::<usize>()
            + self.norms.iter().map(LayerNorm::num_params).sum::<usize>()
    }

    /// The layers, in order (for inference copies such as [`super::bf16::MlpBf16`]).
    pub fn linears(&self) -> &[Linear] {
        &self.linears
    }
    /// The LayerNorms after each hidden layer (empty without LayerNorm).
    pub fn norms(&self) -> &[LayerNorm] {
        &self.norms
    }
    /// The LayerNorms with their gamma and beta copied out of `params` into a buffer of
    /// their own, the returned norms' offsets pointing into it (for inference copies).
    pub fn norms_copied(&self, params: &[f32]) -> (Vec<LayerNorm>, Vec<f32>) {
        let mut copied = Vec::new();
        let norms = self
            .norms
            .iter()
            .map(|n| {
                let offset = copied.len();
                copied.extend_from_slice(&params[n.offset..n.offset + n.num_params()]);
                LayerNorm { features: n.features, offset, eps: n.eps }
            })
            .collect();
        (norms, copied)
    }

    fn hidden(&self) -> usize {
        self.linears.len() - 1
    }

    /// The input of layer `k`: `x` for the first, else the previous hidden layer's output
    /// (normalised when LayerNorm is on).
    fn layer_input<'a, T>(&self, k: usize, x: &'a [T], act: &'a [Vec<T>], normed: &'a [Vec<T>]) -> &'a [T] {
        match (k, self.config.layer_norm) {
            (0, _) => x,
            (_, true) => &normed[k - 1],
            (_, false) => &act[k - 1],
        }
    }

    fn ensure<T: Float>(&self, cache: &mut MlpCache<T>, batch: usize) {
        if cache.batch == batch
            && cache.widths == self.config.widths
            && cache.activation == Some(self.config.activation)
        {
            return;
        }
        let h = self.hidden();
        let widths = &self.config.widths;
        cache.batch = batch;
        cache.widths.clone_from(widths);
        cache.activation = Some(self.config.activation);
        cache.pre = (0..h).map(|k| vec![T::zero(); widths[k + 1] * batch]).collect();
        cache.normed = if self.config.layer_norm { cache.pre.clone() } else { Vec::new() };
        cache.act = cache.pre.clone();
        cache.tanh = if self.config.activation == Activation::Gelu { cache.pre.clone() } else { Vec::new() };
        cache.out = vec![T::zero(); self.outputs() * batch];
        let widest = widths.iter().max().unwrap() * batch;
        cache.grad_a = vec![T::zero(); widest];
        cache.grad_b = vec![T::zero(); widest];
        cache.dropped = vec![T::zero(); 2 * widths.iter().max().unwrap()];
    }

    /// Forward pass of `x` `[inputs x batch]`; returns the output `[outputs x batch]`.
    pub fn forward<'c, T: Float>(&self, params: &[T], x: &[T], batch: usize, cache: &'c mut MlpCache<T>) -> &'c [T] {
        assert_eq!(x.len(), self.inputs() * batch, "MLP input: expected {} x {batch} values", self.inputs());
        self.ensure(cache, batch);
        let h = self.hidden();
        let ln = self.config.layer_norm;
        cache.trained = true;
        let MlpCache { pre, normed, act, tanh, out, .. } = cache;
        for k in 0..h {
            let input = self.layer_input(k, x, act, normed);
            self.linears[k].forward_without_bias(params, input, batch, &mut pre[k]);
            let tanh = tanh.get_mut(k).map(|t| &mut t[..]);
            self.hidden_forward_tail(k, params, &mut pre[k], &mut act[k], tanh, ln.then(|| &mut normed[k][..]));
        }
        let input = self.layer_input(h, x, act, normed);
        self.linears[h].forward(params, input, batch, out);
        out
    }

    /// The forward pass alone, for outputs that no backward pass follows (a target
    /// network, an advantage, acting): the same output bits as [`Mlp::forward`], each hidden
    /// layer computed in place in one buffer, so less memory is written. A backward pass
    /// needs [`Mlp::forward`] first.
    pub fn forward_inference<'c, T: Float>(
        &self,
        params: &[T],
        x: &[T],
        batch: usize,
        cache: &'c mut MlpCache<T>,
    ) -> &'c [T] {
        assert_eq!(x.len(), self.inputs() * batch, "MLP input: expected {} x {batch} values", self.inputs());
        self.ensure(cache, batch);
        cache.trained = false;
        let h = self.hidden();
        let MlpCache { pre, out, .. } = cache;
        for k in 0..h {
            let (done, rest) = pre.split_at_mut(k);
            let input = if k == 0 { x } else { &done[k - 1][..] };
            self.linears[k].forward_without_bias(params, input, batch, &mut rest[0]);
            self.hidden_inference_tail(k, params, &mut rest[0]);
        }
        let input = if h == 0 { x } else { &pre[h - 1][..] };
        self.linears[h].forward(params, input, batch, out);
        out
    }

    /// Backward pass after `forward` with the same `x` and cache: accumulates parameter
    /// gradients into `grads`; writes dL/dx into `dx` when given.
    pub fn backward<T: Float>(
        &self,
        params: &[T],
        grads: &mut [T],
        x: &[T],
        batch: usize,
        cache: &mut MlpCache<T>,
        dout: &[T],
        dx: Option<&mut [T]>,
    ) {
        assert!(cache.trained, "MLP backward after an inference forward pass");
        let widths = &self.config.widths;
        let mut dx = dx;
        let MlpCache { pre, normed, act, tanh, grad_a, grad_b, .. } = cache;
        // grad_a holds dL/d(output of layer k) as we walk down.
        grad_a[..dout.len()].copy_from_slice(dout);
        for k in (0..=self.hidden()).rev() {
            let n_out = widths[k + 1] * batch;
            let n_in = widths[k] * batch;
            let input = self.layer_input(k, x, act, normed);
            if k < self.hidden() {
                let (a, b) = (&mut grad_a[..n_out], &mut grad_b[..n_out]);
                let (bias, norm) = match self.config.layer_norm {
                    true => {
                        let (lin, ln) = (&self.linears[k], &self.norms[k]);
                        let (lo, hi) = (lin.offset + lin.inputs * lin.outputs, ln.offset);
                        // The bias's gradient and the LayerNorm's lie apart in the buffer.
                        let (below, above) = grads.split_at_mut(hi);
                        let (gg, gb) = above[..2 * ln.features].split_at_mut(ln.features);
                        (&mut below[lo..lo + lin.outputs], Some((gg, gb)))
                    }
                    false => (self.linears[k].bias_grad_mut(grads), None),
                };
                let t = tanh.get(k).map(|t| &t[..]);
                self.hidden_backward_tail(k, params, &pre[k], t, &act[k], a, b, Some(bias), norm);
            }
            let d = &grad_a[..n_out];
            if k == 0 {
                let want = dx.take().map(|dx| &mut dx[..n_in]);
                match k < self.hidden() {
                    true => self.linears[0].weight_backward(params, grads, input, d, batch, want),
                    false => self.linears[0].backward(params, grads, input, d, batch, want),
                }
            } else {
                let into = Some(&mut grad_b[..n_in]);
                match k < self.hidden() {
                    true => self.linears[k].weight_backward(params, grads, input, d, batch, into),
                    false => self.linears[k].backward(params, grads, input, d, batch, into),
                }
                std::mem::swap(grad_a, grad_b);
            }
        }
    }
}

impl Mlp {
    /// Hidden layer `k`'s element-wise tail after its product, one sample (column) at a
    /// time while it is in cache: the bias into `pre`, the activation into `act` (GELU's
    /// tanh into `tanh`, given for GELU), the LayerNorm into `normed` (when given). The same
    /// operations, element for element, as `Linear::forward`, `Activation::forward` and
    /// `LayerNorm::forward` one after another, so the same bits.
    fn hidden_forward_tail<T: Float>(
        &self,
        k: usize,
        params: &[T],
        pre: &mut [T],
        act: &mut [T],
        tanh: Option<&mut [T]>,
        normed: Option<&mut [T]>,
    ) {
        let f = self.config.widths[k + 1];
        let bias = self.linears[k].bias(params);
        let activation = self.config.activation;
        let norm = normed.map(|n| (&self.norms[k], n));
        super::simd::dispatch(
            #[inline(always)]
            || {
                let cols = pre.chunks_exact_mut(f).zip(act.chunks_exact_mut(f));
                let mut tanh_cols = tanh.map(|t| t.chunks_exact_mut(f));
                let mut norm_cols = norm.map(|(ln, n)| (ln, n.chunks_exact_mut(f)));
                for (p, a) in cols {
                    for (v, &b) in p.iter_mut().zip(bias) {
                        *v += b;
                    }
                    match tanh_cols.as_mut().and_then(|t| t.next()) {
                        Some(t) => gelu_column(p, t, a),
                        None => activation.apply(p, a),
                    }
                    if let Some((ln, cols)) = norm_cols.as_mut() {
                        ln.forward_column(params, a, cols.next().expect("a LayerNorm column per sample"));
                    }
                }
            },
        )
    }

    /// [`Mlp::hidden_forward_tail`] in place for an inference pass: bias, activation and
    /// LayerNorm on each column of `h`, the same operations (so the same bits) with nothing
    /// kept.
    fn hidden_inference_tail<T: Float>(&self, k: usize, params: &[T], h: &mut [T]) {
        let f = self.config.widths[k + 1];
        let bias = self.linears[k].bias(params);
        let activation = self.config.activation;
        let norm = self.config.layer_norm.then(|| &self.norms[k]);
        super::simd::dispatch(
            #[inline(always)]
            || {
                for col in h.chunks_exact_mut(f) {
                    for (v, &b) in col.iter_mut().zip(bias) {
                        *v += b;
                    }
                    activation.apply_in_place(col);
                    if let Some(ln) = norm {
                        ln.forward_column_in_place(params, col);
                    }
                }
            },
        )
    }

    /// Back through hidden layer `k`'s LayerNorm (when the MLP has one) and its activation,
    /// one sample at a time: `grad_a` holds d(layer output) on entry and d(pre-activation)
    /// on return, `grad_b` is scratch. Accumulates the LayerNorm's dgamma and dbeta into
    /// `norm` (when it has one) and the layer's bias gradient (the column sums of the
    /// returned d(pre-activation)) into `bias` (when given). The same operations, column by
    /// column in order, as `LayerNorm::backward`, `Activation::backward` and
    /// `Linear::backward`'s bias pass one after another, so the same bits.
    fn hidden_backward_tail<T: Float>(
        &self,
        k: usize,
        params: &[T],
        pre: &[T],
        tanh: Option<&[T]>,
        act: &[T],
        grad_a: &mut [T],
        grad_b: &mut [T],
        mut bias: Option<&mut [T]>,
        norm: Option<(&mut [T], &mut [T])>,
    ) {
        let f = self.config.widths[k + 1];
        let activation = self.config.activation;
        let mut add_bias = |col: &[T]| {
            if let Some(gb) = bias.as_deref_mut() {
                for (g, &d) in gb.iter_mut().zip(col) {
                    *g += d;
                }
            }
        };
        super::simd::dispatch(
            #[inline(always)]
            || {
                let mut norm = norm.map(|(gg, gb)| (&self.norms[k], gg, gb));
                let mut tanh_cols = tanh.map(|t| t.chunks_exact(f));
                let cols = pre.chunks_exact(f).zip(act.chunks_exact(f));
                for ((p, a), (ga, gb)) in cols.zip(grad_a.chunks_exact_mut(f).zip(grad_b.chunks_exact_mut(f))) {
                    let t = tanh_cols.as_mut().map(|t| t.next().expect("a tanh column per sample"));
                    match norm.as_mut() {
                        Some((ln, ggamma, gbeta)) => {
                            ln.backward_column(params, ggamma, gbeta, a, ga, gb);
                            match t {
                                Some(t) => gelu_grad_column(p, t, gb, ga),
                                None => activation.apply_backward(p, gb, ga),
                            }
                        }
                        None => match t {
                            Some(t) => {
                                gb.copy_from_slice(ga);
                                gelu_grad_column(p, t, gb, ga);
                            }
                            None => activation.apply_backward_in_place(p, ga),
                        },
                    }
                    add_bias(ga);
                }
            },
        )
    }
}

impl Mlp {
    /// The input gradient alone after `forward` with the same cache: writes dL/dx for the
    /// inputs in `inputs` into `dx` `[inputs.len() x batch]`, computing no parameter gradient
    /// (a loss that flows through this MLP into another's parameters, as DDPG's actor loss
    /// through the critic). The same bits as those rows of [`Mlp::backward`]'s `dx`.
    pub fn input_gradient<T: Float>(
        &self,
        params: &[T],
        batch: usize,
        cache: &mut MlpCache<T>,
        dout: &[T],
        inputs: std::ops::Range<usize>,
        dx: &mut [T],
    ) {
        let widths = &self.config.widths;
        assert!(cache.trained, "MLP input gradient after an inference forward pass");
        let MlpCache { pre, act, tanh, grad_a, grad_b, dropped, .. } = cache;
        grad_a[..dout.len()].copy_from_slice(dout);
        for k in (0..=self.hidden()).rev() {
            let n_out = widths[k + 1] * batch;
            let n_in = widths[k] * batch;
            if k < self.hidden() {
                let (a, b) = (&mut grad_a[..n_out], &mut grad_b[..n_out]);
                let f = widths[k + 1];
                let norm = self.config.layer_norm.then(|| {
                    let (gg, gb) = dropped[..2 * f].split_at_mut(f);
                    (gg, gb)
                });
                let t = tanh.get(k).map(|t| &t[..]);
                self.hidden_backward_tail(k, params, &pre[k], t, &act[k], a, b, None, norm);
            }
            if k == 0 {
                let rows = inputs.len() * batch;
                self.linears[0].input_gradient(params, &grad_a[..n_out], batch, inputs.clone(), &mut dx[..rows]);
            } else {
                let all = 0..widths[k];
                self.linears[k].input_gradient(params, &grad_a[..n_out], batch, all, &mut grad_b[..n_in]);
                std::mem::swap(grad_a, grad_b);
            }
        }
    }
}

/// Checkpoint names, PyTorch's layouts: `PREFIX.layers.K.weight` [out, in],
/// `PREFIX.layers.K.bias` [out], `PREFIX.norms.K.weight` / `.bias` [features].
impl Mlp {
    pub fn tensor_shapes(&self, prefix: &str) -> Vec<(String, Vec<usize>)> {
        let mut v: Vec<_> = self
            .linears
            .iter()
            .enumerate()
            .flat_map(|(k, l)| l.tensor_shapes(&format!("{prefix}.layers.{k}")))
            .collect();
        v.extend(self.norms.iter().enumerate().flat_map(|(k, n)| n.tensor_shapes(&format!("{prefix}.norms.{k}"))));
        v
    }

    /// The parameters as named row-major tensors.
    pub fn tensors(&self, params: &[f32], prefix: &str) -> Vec<super::checkpoint::Tensor> {
        let mut v: Vec<_> = self
            .linears
            .iter()
            .enumerate()
            .flat_map(|(k, l)| l.tensors(params, &format!("{prefix}.layers.{k}")))
            .collect();
        v.extend(self.norms.iter().enumerate().flat_map(|(k, n)| n.tensors(params, &format!("{prefix}.norms.{k}"))));
        v
    }

    /// Loads named tensors (checked with `checkpoint::expect_tensors`) into `params`.
    pub fn load_tensors(
        &self,
        params: &mut [f32],
        tensors: &std::collections::BTreeMap<String, super::checkpoint::Tensor>,
        prefix: &str,
    ) {
        for (k, l) in self.linears.iter().enumerate() {
            l.load(params, tensors, &format!("{prefix}.layers.{k}"));
        }
        for (k, n) in self.norms.iter().enumerate() {
            n.load(params, tensors, &format!("{prefix}.norms.{k}"));
        }
    }
}

/// An ensemble of identical MLPs in one parameter buffer (IQL's twin value heads): each member
/// has its own weights and initialisation; forward gives each member's output.
#[derive(Clone, Debug, PartialEq)]
pub struct Ensemble {
    pub members: Vec<Mlp>,
}

impl Ensemble {
    pub fn new<T: Float>(params: &mut Params<T>, config: MlpConfig, members: usize, rng: &mut Rng) -> Ensemble {
        Ensemble { members: (0..members).map(|_| Mlp::new(params, config.clone(), rng)).collect() }
    }

    /// Forward of every member on the same input; `caches` holds one cache per member.
    pub fn forward<'c, T: Float>(
        &self,
        params: &[T],
        x: &[T],
        batch: usize,
        caches: &'c mut Vec<MlpCache<T>>,
    ) -> Vec<&'c [T]> {
        caches.resize_with(self.members.len(), MlpCache::default);
        self.members.iter().zip(caches.iter_mut()).map(|(m, c)| m.forward(params, x, batch, c)).collect()
    }

    /// [`Mlp::forward_inference`] of every member (outputs no backward pass follows).
    pub fn forward_inference<'c, T: Float>(
        &self,
        params: &[T],
        x: &[T],
        batch: usize,
        caches: &'c mut Vec<MlpCache<T>>,
    ) -> Vec<&'c [T]> {
        caches.resize_with(self.members.len(), MlpCache::default);
        self.members.iter().zip(caches.iter_mut()).map(|(m, c)| m.forward_inference(params, x, batch, c)).collect()
    }

    /// Each member's output on `x`, copied out of the caches: a training pass
    /// ([`Ensemble::forward`]) when `train`, else an inference pass (the same bits).
    pub fn outputs<T: Float>(
        &self,
        params: &[T],
        x: &[T],
        batch: usize,
        caches: &mut Vec<MlpCache<T>>,
        train: bool,
    ) -> Vec<Vec<T>> {
        let out = match train {
            true => self.forward(params, x, batch, caches),
            false => self.forward_inference(params, x, batch, caches),
        };
        out.into_iter().map(<[T]>::to_vec).collect()
    }

    /// The mean over the members' outputs (from [`Ensemble::outputs`]) of row `b`.
    pub fn mean_of<T: Float>(outputs: &[Vec<T>], b: usize) -> T {
        outputs.iter().map(|m| m[b]).reduce(|a, x| a + x).unwrap_or(T::zero()) / T::from_f64(outputs.len() as f64)
    }

    /// Backward of member `k` (its cache from the last forward) with upstream gradient `dout`.
    pub fn backward_member<T: Float>(
        &self,
        k: usize,
        params: &[T],
        grads: &mut [T],
        x: &[T],
        batch: usize,
        caches: &mut [MlpCache<T>],
        dout: &[T],
    ) {
        self.members[k].backward(params, grads, x, batch, &mut caches[k], dout, None);
    }
}
