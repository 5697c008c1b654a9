//! Multi-layer perceptron: Linear -> activation -> [LayerNorm] for each hidden layer, then a
//! final Linear (OGBench's `MLP` layout, and the PyTorch peer's).

use qphil_data::rng::Rng;

use super::activation::Activation;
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
    /// The widths of the MLP the buffers were sized for (a cache may serve several MLPs).
    widths: Vec<usize>,
    /// Per hidden layer: linear output, activation output, normalised output (with LayerNorm).
    pre: Vec<Vec<T>>,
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
        if cache.batch == batch && cache.widths == self.config.widths {
            return;
        }
        let h = self.hidden();
        let widths = &self.config.widths;
        cache.batch = batch;
        cache.widths.clone_from(widths);
        cache.pre = (0..h).map(|k| vec![T::zero(); widths[k + 1] * batch]).collect();
        cache.normed = if self.config.layer_norm { cache.pre.clone() } else { Vec::new() };
        cache.act = cache.pre.clone();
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
        let MlpCache { pre, normed, act, out, .. } = cache;
        for k in 0..h {
            let input = self.layer_input(k, x, act, normed);
            self.linears[k].forward(params, input, batch, &mut pre[k]);
            self.config.activation.forward(&pre[k], &mut act[k]);
            if ln {
                self.norms[k].forward(params, &act[k], batch, &mut normed[k]);
            }
        }
        let input = self.layer_input(h, x, act, normed);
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
        let widths = &self.config.widths;
        let mut dx = dx;
        let MlpCache { pre, normed, act, grad_a, grad_b, .. } = cache;
        // grad_a holds dL/d(output of layer k) as we walk down.
        grad_a[..dout.len()].copy_from_slice(dout);
        for k in (0..=self.hidden()).rev() {
            let n_out = widths[k + 1] * batch;
            let n_in = widths[k] * batch;
            if k < self.hidden() {
                let (a, b) = (&mut grad_a[..n_out], &mut grad_b[..n_out]);
                self.hidden_backward(k, &pre[k], a, b, |norm, dy, d| {
                    norm.backward(params, grads, &act[k], dy, batch, d)
                });
            }
            let input = self.layer_input(k, x, act, normed);
            if k == 0 {
                let want = dx.take();
                self.linears[0].backward(params, grads, input, &grad_a[..n_out], batch, want.map(|d| &mut d[..n_in]));
            } else {
                self.linears[k].backward(params, grads, input, &grad_a[..n_out], batch, Some(&mut grad_b[..n_in]));
                grad_a[..n_in].copy_from_slice(&grad_b[..n_in]);
            }
        }
    }
}

impl Mlp {
    /// Back through hidden layer `k`'s LayerNorm (by `norm_backward(norm, dy, dx)`, when
    /// the MLP has one) and its activation: `grad_a` holds d(layer output) on entry and
    /// d(pre-activation) on return; `grad_b` is scratch.
    fn hidden_backward<T: Float>(
        &self,
        k: usize,
        pre: &[T],
        grad_a: &mut [T],
        grad_b: &mut [T],
        norm_backward: impl FnOnce(&LayerNorm, &[T], &mut [T]),
    ) {
        if self.config.layer_norm {
            norm_backward(&self.norms[k], grad_a, grad_b);
            self.config.activation.backward(pre, grad_b, grad_a);
        } else {
            self.config.activation.backward(pre, grad_a, grad_b);
            grad_a.copy_from_slice(grad_b);
        }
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
        let MlpCache { pre, act, grad_a, grad_b, dropped, .. } = cache;
        grad_a[..dout.len()].copy_from_slice(dout);
        for k in (0..=self.hidden()).rev() {
            let n_out = widths[k + 1] * batch;
            let n_in = widths[k] * batch;
            if k < self.hidden() {
                let (a, b) = (&mut grad_a[..n_out], &mut grad_b[..n_out]);
                let norm_dx = |norm: &LayerNorm, dy: &[T], d: &mut [T]| {
                    norm.input_gradient(params, &act[k], dy, batch, d, dropped)
                };
                self.hidden_backward(k, &pre[k], a, b, norm_dx);
            }
            if k == 0 {
                let rows = inputs.len() * batch;
                self.linears[0].input_gradient(params, &grad_a[..n_out], batch, inputs.clone(), &mut dx[..rows]);
            } else {
                let all = 0..widths[k];
                self.linears[k].input_gradient(params, &grad_a[..n_out], batch, all, &mut grad_b[..n_in]);
                grad_a[..n_in].copy_from_slice(&grad_b[..n_in]);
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
