//! The FMA throughput of one core with nothing else to do: 12 independent chains of fused
//! multiply-adds (AVX-512 where the CPU has it, else AVX2's 256-bit ones), 100M rounds,
//! three times. A yardstick for how fast the host lets this core compute right now (it
//! moves with the host's load): `taskset -c 0 cargo bench -q -p learner --bench fma_peak --`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn chains_avx512(rounds: usize) -> f32 {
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

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn chains_avx2(rounds: usize) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_set1_ps(1.0); 12];
    let (b, c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    for _ in 0..rounds {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(*a, b, c);
        }
    }
    let mut lanes = [0.0f32; 8];
    _mm256_storeu_ps(lanes.as_mut_ptr(), acc.iter().fold(_mm256_setzero_ps(), |s, &a| _mm256_add_ps(s, a)));
    lanes.iter().sum()
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        let rounds = 100_000_000;
        let (name, flops_per_round, run): (&str, usize, unsafe fn(usize) -> f32) =
            if std::is_x86_feature_detected!("avx512f") {
                ("AVX-512", 12 * 32, chains_avx512)
            } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                ("AVX2", 12 * 16, chains_avx2)
            } else {
                println!("this CPU has neither AVX-512F nor AVX2 + FMA");
                return;
            };
        for _ in 0..3 {
            let t = std::time::Instant::now();
            // SAFETY: the CPU has the instruction set chosen above.
            let r = unsafe { run(rounds) };
            let rate = (rounds * flops_per_round) as f64 / t.elapsed().as_secs_f64() / 1e9;
            println!("{rate:.1} GFLOP/s in {name} fused multiply-adds (checksum {r})");
        }
    }
}
