//! The floor under batch-1 MLP 512x3 inference on this machine: the time to read the
//! network's weights once (2.2 MB as f32, 1.1 MB as bf16, 0.56 MB as 8 bits) when they sit
//! in cache from the previous call, by one AVX-512 core summing them with eight
//! independent chains. `taskset -c 0 cargo bench -q -p learner --bench weight_read_bound`
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn sweep(buf: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); 8];
    let mut i = 0;
    while i + 128 <= buf.len() {
        for (g, a) in acc.iter_mut().enumerate() {
            // SAFETY: i + 16 g + 16 <= buf.len() by the loop bound.
            *a = _mm512_add_ps(*a, unsafe { _mm512_loadu_ps(buf.as_ptr().add(i + 16 * g)) });
        }
        i += 128;
    }
    let s = acc.iter().fold(_mm512_setzero_ps(), |s, &a| _mm512_add_ps(s, a));
    _mm512_reduce_add_ps(s)
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        assert!(std::is_x86_feature_detected!("avx512f"), "needs AVX-512");
        let weights = 58 * 512 + 2 * 512 * 512 + 512 * 8;
        for (name, bytes) in [("f32", 4 * weights), ("bf16", 2 * weights), ("8-bit", weights)] {
            let buf = vec![1.0f32; bytes / 4];
            let mut best = f64::MAX;
            let mut sink = 0.0;
            for _ in 0..500 {
                let t = std::time::Instant::now();
                // SAFETY: the CPU has AVX-512F (asserted above).
                sink += unsafe { sweep(std::hint::black_box(&buf)) };
                best = best.min(t.elapsed().as_secs_f64());
            }
            println!(
                "{name:>5} weights, {:.2} MB: {:.1} us per read ({:.0} GB/s)  [{sink}]",
                bytes as f64 / 1e6,
                best * 1e6,
                bytes as f64 / best / 1e9
            );
        }
    }
}
