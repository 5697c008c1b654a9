//! The network core: finite-difference gradient checks in f64, the fast tanh, learning a
//! regression, Adam's clipping, Polyak copies and bitwise determinism.

use learner::nn::activation::Activation;
use learner::nn::adam::{Adam, AdamConfig};
use learner::nn::layer_norm::LayerNorm;
use learner::nn::linear::Linear;
use learner::nn::loss::mse;
use learner::nn::mlp::{Mlp, MlpCache, MlpConfig};
use learner::nn::{fast_exp_f32, fast_tanh_f32, Params};
use qphil_data::rng::Rng;

fn randn(n: usize, rng: &mut Rng) -> Vec<f64> {
    (0..n).map(|_| rng.normal()).collect()
}

/// Relative error as in cs231n: |a - n| / max(|a| + |n|, 1e-8), worst over all entries.
fn worst_relative_error(analytic: &[f64], numeric: &[f64]) -> f64 {
    analytic.iter().zip(numeric).map(|(&a, &n)| (a - n).abs() / (a.abs() + n.abs()).max(1e-8)).fold(0.0, f64::max)
}

/// A forward pass: parameters, input, output.
type Forward<'a> = &'a dyn Fn(&[f64], &[f64], &mut [f64]);
/// A backward pass: parameters, gradients (accumulated), input, upstream gradient, dx.
type Backward<'a> = &'a dyn Fn(&[f64], &mut [f64], &[f64], &[f64], &mut [f64]);

/// Checks d(sum(r * f(p, x)))/dp and /dx by central differences. `f` writes its output; `b`
/// runs the backward pass with upstream gradient r, accumulating dp into grads and writing dx.
fn check(params: &mut Params<f64>, x: &mut [f64], out_len: usize, f: Forward, b: Backward, what: &str) {
    let mut rng = Rng::new(99);
    let r = randn(out_len, &mut rng);
    let loss = |p: &[f64], x: &[f64]| {
        let mut y = vec![0.0; out_len];
        f(p, x, &mut y);
        y.iter().zip(&r).map(|(a, b)| a * b).sum::<f64>()
    };
    params.zero_grad();
    let mut dx = vec![0.0; x.len()];
    let values = params.values.clone();
    b(&values, &mut params.grads, x, &r, &mut dx);
    let h = 1e-6;
    let mut num_p = vec![0.0; params.len()];
    for i in 0..params.len() {
        let mut p = params.values.clone();
        p[i] += h;
        let up = loss(&p, x);
        p[i] -= 2.0 * h;
        num_p[i] = (up - loss(&p, x)) / (2.0 * h);
    }
    let mut num_x = vec![0.0; x.len()];
    for i in 0..x.len() {
        let keep = x[i];
        x[i] = keep + h;
        let up = loss(&params.values, x);
        x[i] = keep - h;
        num_x[i] = (up - loss(&params.values, x)) / (2.0 * h);
        x[i] = keep;
    }
    let ep = worst_relative_error(&params.grads, &num_p);
    let ex = worst_relative_error(&dx, &num_x);
    assert!(ep < 1e-5 && ex < 1e-5, "{what}: worst relative error params {ep:e}, inputs {ex:e}");
}

#[test]
fn linear_gradients() {
    let mut rng = Rng::new(1);
    let mut params = Params::<f64>::new();
    let lin = Linear::new(&mut params, 5, 3, &mut rng);
    let batch = 4;
    let mut x = randn(5 * batch, &mut rng);
    let l = lin.clone();
    check(
        &mut params,
        &mut x,
        3 * batch,
        &|p, x, y| l.forward(p, x, batch, y),
        &|p, g, x, dy, dx| lin.backward(p, g, x, dy, batch, Some(dx)),
        "linear",
    );
}

#[test]
fn activation_gradients() {
    let mut rng = Rng::new(2);
    for act in [Activation::Gelu, Activation::Relu] {
        // Keep ReLU inputs away from its kink.
        let mut x: Vec<f64> =
            randn(12, &mut rng).into_iter().map(|v| if v.abs() < 0.05 { v + 0.2 } else { v }).collect();
        let mut params = Params::<f64>::new();
        check(
            &mut params,
            &mut x,
            12,
            &|_, x, y| act.forward(x, y),
            &|_, _, x, dy, dx| act.backward(x, dy, dx),
            &format!("{act:?}"),
        );
    }
}

#[test]
fn layer_norm_gradients() {
    let mut rng = Rng::new(3);
    let mut params = Params::<f64>::new();
    let ln = LayerNorm::new(&mut params, 6);
    // Non-trivial gamma and beta.
    for v in params.values.iter_mut() {
        *v += 0.3 * rng.normal();
    }
    let batch = 3;
    let mut x = randn(6 * batch, &mut rng);
    let l = ln.clone();
    check(
        &mut params,
        &mut x,
        6 * batch,
        &|p, x, y| l.forward(p, x, batch, y),
        &|p, g, x, dy, dx| ln.backward(p, g, x, dy, batch, dx),
        "layer norm",
    );
}

#[test]
fn mse_gradient() {
    let mut rng = Rng::new(4);
    let target = randn(10, &mut rng);
    let mut x = randn(10, &mut rng);
    let mut params = Params::<f64>::new();
    let t2 = target.clone();
    // Output = the loss itself (1 value).
    check(
        &mut params,
        &mut x,
        1,
        &|_, x, y| {
            let mut g = vec![0.0; x.len()];
            y[0] = mse(x, &t2, &mut g);
        },
        &|_, _, x, dy, dx| {
            mse(x, &target, dx);
            dx.iter_mut().for_each(|d| *d *= dy[0]);
        },
        "mse",
    );
}

#[test]
fn mlp_gradients() {
    for (act, ln) in [(Activation::Gelu, true), (Activation::Relu, false), (Activation::Gelu, false)] {
        let mut rng = Rng::new(5);
        let mut params = Params::<f64>::new();
        let mlp =
            Mlp::new(&mut params, MlpConfig { widths: vec![4, 7, 6, 3], activation: act, layer_norm: ln }, &mut rng);
        assert_eq!(mlp.num_params(), params.len());
        let batch = 5;
        let mut x = randn(4 * batch, &mut rng);
        let cache = std::cell::RefCell::new(MlpCache::default());
        let m = mlp.clone();
        check(
            &mut params,
            &mut x,
            3 * batch,
            &|p, x, y| y.copy_from_slice(m.forward(p, x, batch, &mut cache.borrow_mut())),
            &|p, g, x, dy, dx| {
                let mut c = MlpCache::default();
                mlp.forward(p, x, batch, &mut c);
                mlp.backward(p, g, x, batch, &mut c, dy, Some(dx));
            },
            &format!("mlp {act:?} layer_norm={ln}"),
        );
    }
}

#[test]
fn fast_tanh_is_accurate() {
    let mut worst = 0.0f64;
    for k in -200_000..=200_000 {
        let x = k as f32 * 5e-5;
        worst = worst.max((fast_tanh_f32(x) as f64 - (x as f64).tanh()).abs());
    }
    for x in [-30.0f32, -9.0, 9.0, 30.0] {
        worst = worst.max((fast_tanh_f32(x) as f64 - (x as f64).tanh()).abs());
    }
    assert!(worst < 5e-7, "worst error {worst:e}");
}

fn regression_data(n: usize, rng: &mut Rng) -> (Vec<f32>, Vec<f32>) {
    let x: Vec<f32> = (0..2 * n).map(|_| rng.uniform(-2.0, 2.0) as f32).collect();
    let y: Vec<f32> = x.chunks_exact(2).map(|p| p[0].sin() + 0.5 * p[1] * p[1]).collect();
    (x, y)
}

fn train(seed: u64, steps: usize) -> (Params<f32>, f32) {
    let mut rng = Rng::new(seed);
    let mut params = Params::<f32>::new();
    let mlp = Mlp::new(
        &mut params,
        MlpConfig { widths: vec![2, 64, 64, 1], activation: Activation::Gelu, layer_norm: true },
        &mut rng,
    );
    let mut opt = Adam::new(AdamConfig { lr: 3e-3, ..Default::default() }, &params);
    let (x, y) = regression_data(256, &mut rng);
    let mut cache = MlpCache::default();
    let mut grad = vec![0.0f32; 256];
    let mut loss = f32::NAN;
    for _ in 0..steps {
        params.zero_grad();
        let out = mlp.forward(&params.values, &x, 256, &mut cache);
        loss = mse(out, &y, &mut grad);
        let values = params.values.clone();
        mlp.backward(&values, &mut params.grads, &x, 256, &mut cache, &grad, None);
        opt.step(&mut params);
    }
    (params, loss)
}

#[test]
fn an_mlp_fits_a_small_regression() {
    let (_, first) = train(0, 1);
    let (_, last) = train(0, 1500);
    assert!(first > 0.3, "initial loss {first}");
    assert!(last < 0.01, "loss after 1500 steps {last}");
}

#[test]
fn same_seed_same_parameters_bit_for_bit() {
    let (a, _) = train(7, 50);
    let (b, _) = train(7, 50);
    let (c, _) = train(8, 50);
    assert!(a.values.iter().zip(&b.values).all(|(x, y)| x.to_bits() == y.to_bits()));
    assert_ne!(a.values, c.values);
}

#[test]
fn adam_clips_the_global_norm_and_polyak_averages() {
    let mut p = Params::<f64>::new();
    p.alloc(2);
    p.grads.copy_from_slice(&[30.0, 40.0]); // norm 50
    let mut clipped = Adam::new(AdamConfig { lr: 0.1, clip_norm: Some(5.0), ..Default::default() }, &p);
    let mut q = p.clone();
    clipped.step(&mut p);
    // Adam's first step moves each parameter by lr * sign(g) whatever the scale (up to eps).
    assert!((p.values[0] + 0.1).abs() < 1e-6 && (p.values[1] + 0.1).abs() < 1e-6, "{:?}", p.values);
    let mut plain = Adam::new(AdamConfig { lr: 0.1, ..Default::default() }, &q);
    plain.step(&mut q);
    assert!((q.values[0] - p.values[0]).abs() < 1e-6);
    // The second step differs: clipped first moments are 10x smaller than unclipped ones.
    p.grads.copy_from_slice(&[-3.0, -4.0]);
    q.grads.copy_from_slice(&[-3.0, -4.0]);
    clipped.step(&mut p);
    plain.step(&mut q);
    assert!((p.values[0] - q.values[0]).abs() > 1e-3, "{:?} vs {:?}", p.values, q.values);

    let mut target = Params::<f64>::new();
    target.alloc(2);
    let mut online = Params::<f64>::new();
    online.alloc(2);
    online.values.copy_from_slice(&[1.0, -2.0]);
    target.polyak_from(&online, 0.005);
    assert_eq!(target.values, vec![0.005, -0.01]);
}

#[test]
fn checkpoints_round_trip_and_refuse_mismatches() {
    use learner::nn::checkpoint::{expect_tensors, from_bytes, to_bytes};
    let mut rng = Rng::new(11);
    let mut params = Params::<f32>::new();
    let cfg = MlpConfig { widths: vec![3, 5, 2], activation: Activation::Gelu, layer_norm: true };
    let mlp = Mlp::new(&mut params, cfg.clone(), &mut rng);
    let config = serde_json::json!({"widths": [3, 5, 2], "activation": "gelu", "layer_norm": true});
    let bytes = to_bytes(&mlp.tensors(&params.values, "value"), &config);
    let (tensors, back_config) = from_bytes(&bytes).unwrap();
    assert_eq!(back_config, config);
    assert_eq!(tensors[0].name, "value.layers.0.weight");
    assert_eq!(tensors[0].shape, vec![5, 3]);
    let named = expect_tensors(tensors, &mlp.tensor_shapes("value")).unwrap();
    let mut loaded = Params::<f32>::new();
    let mlp2 = Mlp::new(&mut loaded, cfg.clone(), &mut Rng::new(12));
    assert_ne!(loaded.values, params.values);
    mlp2.load_tensors(&mut loaded.values, &named, "value");
    assert_eq!(loaded.values, params.values);
    // Same outputs.
    let x = [0.1f32, -0.4, 0.9, 1.0, 0.0, -1.0];
    let (mut c1, mut c2) = (MlpCache::default(), MlpCache::default());
    assert_eq!(mlp.forward(&params.values, &x, 2, &mut c1), mlp2.forward(&loaded.values, &x, 2, &mut c2));

    // Truncated: cut in the data, cut in the header.
    let e = from_bytes(&bytes[..bytes.len() - 4]).unwrap_err().to_string();
    assert!(e.contains("truncated") && e.contains("runs past the end"), "{e}");
    let e = from_bytes(&bytes[..20]).unwrap_err().to_string();
    assert!(e.contains("truncated"), "{e}");
    // A model of another shape refuses the tensors, naming the first that differs.
    let mut other = Params::<f32>::new();
    let wide = Mlp::new(&mut other, MlpConfig { widths: vec![3, 6, 2], ..cfg }, &mut rng);
    let (tensors, _) = from_bytes(&bytes).unwrap();
    let e = expect_tensors(tensors, &wide.tensor_shapes("value")).unwrap_err().to_string();
    assert!(e.contains("value.layers.0.weight") && e.contains("[5, 3]") && e.contains("[6, 3]"), "{e}");
    let (tensors, _) = from_bytes(&bytes).unwrap();
    let e = expect_tensors(tensors, &mlp.tensor_shapes("policy")).unwrap_err().to_string();
    assert!(e.contains("policy.layers.0.weight") && e.contains("missing"), "{e}");
}

/// safetensors' own reader loads qphil checkpoints (`safetensors.numpy`, the same parser as
/// `safetensors.torch.load_file`). Needs a Python with safetensors and NumPy in QPHIL_PYTHON
/// (else python3); .ci/run provides one. Without one the test says so and checks nothing more.
#[test]
fn safetensors_reads_qphil_checkpoints() {
    let python = std::env::var("QPHIL_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = std::process::Command::new(&python)
        .args(["-c", "import safetensors.numpy"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        eprintln!("safetensors_reads_qphil_checkpoints: no safetensors in `{python}`, skipped (set QPHIL_PYTHON)");
        return;
    }
    let mut params = Params::<f32>::new();
    let mlp = Mlp::new(
        &mut params,
        MlpConfig { widths: vec![3, 4, 2], activation: Activation::Relu, layer_norm: true },
        &mut Rng::new(1),
    );
    let bytes =
        learner::nn::checkpoint::to_bytes(&mlp.tensors(&params.values, "m"), &serde_json::json!({"widths": [3, 4, 2]}));
    let f = std::env::temp_dir().join(format!("qphil-st-{}.safetensors", std::process::id()));
    std::fs::write(&f, &bytes).unwrap();
    let script = r#"
import json, sys
from safetensors import safe_open
from safetensors.numpy import load_file
t = load_file(sys.argv[1])
with safe_open(sys.argv[1], framework="np") as f:
    meta = f.metadata()
print(json.dumps({"shapes": {k: list(v.shape) for k, v in t.items()}, "w00": float(t["m.layers.0.weight"][0, 1]), "config": json.loads(meta["config"])}))
"#;
    let o = std::process::Command::new(&python).arg("-c").arg(script).arg(&f).output().unwrap();
    std::fs::remove_file(&f).unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["shapes"]["m.layers.0.weight"], serde_json::json!([4, 3]));
    assert_eq!(v["shapes"]["m.norms.0.bias"], serde_json::json!([4]));
    assert_eq!(v["config"]["widths"], serde_json::json!([3, 4, 2]));
    // Row 0, column 1 of PyTorch's [out, in] weight is W(0, 1): in the flat column-major buffer at 1 * out + 0.
    assert_eq!(v["w00"].as_f64().unwrap() as f32, params.values[4]);
}

#[test]
fn an_ensemble_has_independent_members() {
    use learner::nn::mlp::Ensemble;
    let mut rng = Rng::new(21);
    let mut params = Params::<f64>::new();
    let cfg = MlpConfig { widths: vec![3, 8, 1], activation: Activation::Gelu, layer_norm: true };
    let ens = Ensemble::new(&mut params, cfg, 2, &mut rng);
    let per = ens.members[0].num_params();
    assert_eq!(params.len(), 2 * per);
    let x = [0.5, -0.2, 0.1, 1.0, 0.3, -0.7];
    let mut caches = Vec::new();
    let outs: Vec<Vec<f64>> = ens.forward(&params.values, &x, 2, &mut caches).into_iter().map(|o| o.to_vec()).collect();
    assert_ne!(outs[0], outs[1], "members share weights");
    // Member 1's backward touches only member 1's parameters.
    let values = params.values.clone();
    ens.backward_member(1, &values, &mut params.grads, &x, 2, &mut caches, &[1.0, 1.0]);
    assert!(params.grads[..per].iter().all(|&g| g == 0.0));
    assert!(params.grads[per..].iter().any(|&g| g != 0.0));
}

#[test]
fn fast_exp_is_accurate() {
    let mut worst = 0.0f64;
    for k in -870_000..=880_000 {
        let x = k as f32 * 1e-4;
        let exact = (x as f64).exp();
        worst = worst.max((fast_exp_f32(x) as f64 - exact).abs() / exact);
    }
    assert!(worst < 3e-7, "worst relative error {worst:e}");
    assert!(fast_exp_f32(-1000.0) > 0.0 && fast_exp_f32(-1000.0) < 1e-37);
    assert!(fast_exp_f32(1000.0).is_finite());
}

#[test]
fn the_input_gradient_alone_has_the_backward_passes_bits() {
    for layer_norm in [true, false] {
        let mut rng = Rng::new(5);
        let mut params = Params::<f32>::new();
        let widths = vec![21, 40, 33, 3];
        let mlp = Mlp::new(&mut params, MlpConfig { widths, activation: Activation::Gelu, layer_norm }, &mut rng);
        let batch = 19;
        let x: Vec<f32> = (0..21 * batch).map(|_| rng.normal() as f32).collect();
        let dout: Vec<f32> = (0..3 * batch).map(|_| rng.normal() as f32).collect();
        let mut cache = MlpCache::default();
        mlp.forward(&params.values, &x, batch, &mut cache);
        let mut full = vec![0.0; 21 * batch];
        params.zero_grad();
        let values = params.values.clone();
        mlp.backward(&values, &mut params.grads, &x, batch, &mut cache, &dout, Some(&mut full));
        assert!(params.grads.iter().any(|&g| g != 0.0));
        for rows in [0..21, 13..21, 4..9] {
            mlp.forward(&values, &x, batch, &mut cache);
            let mut part = vec![f32::NAN; rows.len() * batch];
            mlp.input_gradient(&values, batch, &mut cache, &dout, rows.clone(), &mut part);
            for b in 0..batch {
                for (i, r) in rows.clone().enumerate() {
                    let (want, got) = (full[b * 21 + r], part[b * rows.len() + i]);
                    assert_eq!(
                        want.to_bits(),
                        got.to_bits(),
                        "layer_norm {layer_norm}, rows {rows:?}, sample {b}, input {r}"
                    );
                }
            }
        }
    }
}

/// The MLP's fused passes (each hidden layer's bias, activation and LayerNorm one sample at
/// a time; inference in place) against its layers called one after another: the same bits.
#[test]
fn the_fused_mlp_passes_have_the_layers_bits() {
    for (activation, layer_norm) in
        [(Activation::Gelu, true), (Activation::Relu, true), (Activation::Gelu, false), (Activation::Relu, false)]
    {
        let what = format!("{activation:?}, layer_norm {layer_norm}");
        let mut rng = Rng::new(8);
        let mut params = Params::<f32>::new();
        let widths = vec![21, 40, 33, 3];
        let mlp = Mlp::new(&mut params, MlpConfig { widths: widths.clone(), activation, layer_norm }, &mut rng);
        let batch = 19;
        let x: Vec<f32> = (0..21 * batch).map(|_| rng.normal() as f32).collect();
        let dout: Vec<f32> = (0..3 * batch).map(|_| rng.normal() as f32).collect();
        let values = params.values.clone();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();

        // The layers one after another.
        let (lin, norms) = (mlp.linears(), mlp.norms());
        let (mut inputs, mut pres, mut acts) = (vec![x.clone()], Vec::new(), Vec::new());
        for k in 0..2 {
            let mut pre = vec![0.0; widths[k + 1] * batch];
            lin[k].forward(&values, &inputs[k], batch, &mut pre);
            let mut act = vec![0.0; pre.len()];
            activation.forward(&pre, &mut act);
            let next = match layer_norm {
                true => {
                    let mut y = vec![0.0; act.len()];
                    norms[k].forward(&values, &act, batch, &mut y);
                    y
                }
                false => act.clone(),
            };
            pres.push(pre);
            acts.push(act);
            inputs.push(next);
        }
        let mut y = vec![0.0; 3 * batch];
        lin[2].forward(&values, &inputs[2], batch, &mut y);
        let mut grads = vec![0.0; values.len()];
        let mut d = vec![0.0; widths[2] * batch];
        lin[2].backward(&values, &mut grads, &inputs[2], &dout, batch, Some(&mut d));
        for k in (0..2).rev() {
            let mut da = vec![0.0; d.len()];
            match layer_norm {
                true => norms[k].backward(&values, &mut grads, &acts[k], &d, batch, &mut da),
                false => da.copy_from_slice(&d),
            }
            let mut dpre = vec![0.0; d.len()];
            activation.backward(&pres[k], &da, &mut dpre);
            d = vec![0.0; widths[k] * batch];
            lin[k].backward(&values, &mut grads, &inputs[k], &dpre, batch, Some(&mut d));
        }

        let mut cache = MlpCache::default();
        let out = mlp.forward(&values, &x, batch, &mut cache).to_vec();
        assert_eq!(bits(&out), bits(&y), "{what}: forward");
        let mut dx = vec![0.0; 21 * batch];
        params.zero_grad();
        mlp.backward(&values, &mut params.grads, &x, batch, &mut cache, &dout, Some(&mut dx));
        assert_eq!(bits(&params.grads), bits(&grads), "{what}: parameter gradients");
        assert_eq!(bits(&dx), bits(&d), "{what}: input gradient");
        let inference = mlp.forward_inference(&values, &x, batch, &mut cache).to_vec();
        assert_eq!(bits(&inference), bits(&y), "{what}: inference forward");
    }
}

#[test]
#[should_panic(expected = "MLP backward after an inference forward pass")]
fn backward_refuses_an_inference_pass() {
    let mut rng = Rng::new(8);
    let mut params = Params::<f32>::new();
    let config = MlpConfig { widths: vec![3, 5, 2], activation: Activation::Gelu, layer_norm: true };
    let mlp = Mlp::new(&mut params, config, &mut rng);
    let x = vec![0.5f32; 3 * 4];
    let mut cache = MlpCache::default();
    mlp.forward(&params.values, &x, 4, &mut cache);
    mlp.forward_inference(&params.values, &x, 4, &mut cache);
    let values = params.values.clone();
    mlp.backward(&values, &mut params.grads, &x, 4, &mut cache, &[1.0; 8], None);
}
