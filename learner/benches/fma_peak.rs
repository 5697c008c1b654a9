//! The FMA throughput of one core with nothing else to do: 12 independent chains of AVX-512
//! fused multiply-adds, 100M rounds, three times. A yardstick for how fast the host lets this
//! core compute right now (it moves with the host's load): `taskset -c 0
//! cargo bench -q -p learner --bench fma_peak --`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn chains(rounds: usize) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_set1_ps(1.0); 12];
    let (b, c) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    for _ in 0..rounds {
        for a in acc.iter_mut() {
            *a = _mm512_fmadd_ps(*a, b, c);
        }
    }
    _mm512_reduce_add_ps(acc.iter().fold(_mm512_setzero_ps(), |s, &a| _mm512_add_ps(s, a)))
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") {
        let rounds = 100_000_000;
        for _ in 0..3 {
            let t = std::time::Instant::now();
            // SAFETY: the CPU has AVX-512F (checked above).
            let r = unsafe { chains(rounds) };
            println!("{:.1} GFLOP/s (checksum {r})", (rounds * 12 * 32) as f64 / t.elapsed().as_secs_f64() / 1e9);
        }
        return;
    }
    println!("this CPU has no AVX-512F");
}
