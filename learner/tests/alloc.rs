//! The inference paths allocate nothing per call once their buffers exist: a counting global
//! allocator watches repeated MLP forward passes and GPT decoding steps.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use learner::nn::activation::Activation;
use learner::nn::gpt::{Gpt, GptConfig};
use learner::nn::mlp::{Mlp, MlpCache, MlpConfig};
use learner::nn::Params;
use qphil_data::rng::Rng;

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn inference_allocates_nothing_once_warm() {
    let mut rng = Rng::new(0);
    let mut params = Params::<f32>::new();
    let mlp = Mlp::new(
        &mut params,
        MlpConfig { widths: vec![58, 64, 64, 8], activation: Activation::Gelu, layer_norm: true },
        &mut rng,
    );
    let x = vec![0.3f32; 58];
    let mut cache = MlpCache::default();
    mlp.forward(&params.values, &x, 1, &mut cache);
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for _ in 0..100 {
        std::hint::black_box(mlp.forward(&params.values, &x, 1, &mut cache));
    }
    assert_eq!(ALLOCATIONS.load(Ordering::SeqCst) - before, 0, "MLP forward allocated");

    let mut copy = learner::nn::bf16::MlpBf16::new(&mlp, &params.values);
    copy.forward(&x);
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for _ in 0..100 {
        std::hint::black_box(copy.forward(&x));
    }
    assert_eq!(ALLOCATIONS.load(Ordering::SeqCst) - before, 0, "bf16 MLP forward allocated");

    let mut copy = learner::nn::int8::MlpInt8::new(&mlp, &params.values);
    copy.forward(&x);
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for _ in 0..100 {
        std::hint::black_box(copy.forward(&x));
    }
    assert_eq!(ALLOCATIONS.load(Ordering::SeqCst) - before, 0, "int8 MLP forward allocated");

    let mut gp = Params::<f32>::new();
    let gpt = Gpt::new(&mut gp, GptConfig { vocab: 16, context: 20, dim: 32, heads: 4, layers: 2 }, &mut rng);
    let mut dec = gpt.decoder::<f32>(3);
    gpt.step(&gp.values, &[1, 2, 3], &mut dec);
    gpt.step(&gp.values, &[1, 2, 3], &mut dec);
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for t in 0..15 {
        std::hint::black_box(gpt.step(&gp.values, &[t % 16, 2, 3], &mut dec));
    }
    assert_eq!(ALLOCATIONS.load(Ordering::SeqCst) - before, 0, "GPT decoding allocated");
}
