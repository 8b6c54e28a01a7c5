//! The machine's fused multiply-add peak: the rate the kernels' GFLOP/s are measured against.
//!
//! Twelve independent FMA chains on the widest registers gemm's kernels use ([`gemm_tier`]):
//! more chains than an FMA unit's latency times the units per core (4-5 cycles x 2 units on
//! current x86 cores), so the loop is bound by throughput, not by any chain's latency. The
//! baseline tier has no FMA: its chains are a multiply and an add on SSE registers.
//!
//! ```
//! use madt_model::kernels::fma_peak;
//! let gflops = fma_peak(1_000);
//! assert!(gflops.per_thread > 0.0 && gflops.threads >= 1);
//! ```

use std::time::Instant;

use super::simd::{SimdTier, gemm_tier};

/// Chains of the loop: enough for two FMA units of latency 5 or one of 12 (see the module).
const CHAINS: usize = 12;

/// What [`fma_peak`] measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FmaPeak {
    /// GFLOP/s of one thread alone (an FMA counted as two FLOPs).
    pub per_thread: f64,
    /// GFLOP/s of every thread of the rayon pool running the loop at once.
    pub all_threads: f64,
    /// Threads of the rayon pool.
    pub threads: usize,
    /// The tier the loop ran.
    pub tier: SimdTier,
}

/// Runs `iterations` rounds of the chains on one thread, then on every thread of the current
/// rayon pool at once ([`rayon::broadcast`]), and returns the rates. The chains run on the
/// tier gemm's kernels run ([`gemm_tier`]): the matrix products are where the kernels' FLOPs
/// are, whatever tier the element-wise kernels are capped at.
pub fn fma_peak(iterations: u64) -> FmaPeak {
    let tier = gemm_tier();
    let flops =
        |threads: usize| threads as f64 * iterations as f64 * CHAINS as f64 * lane_flops(tier);
    let start = Instant::now();
    std::hint::black_box(chains(tier, iterations));
    let one = flops(1) / start.elapsed().as_secs_f64() / 1e9;
    let threads = rayon::current_num_threads();
    let start = Instant::now();
    std::hint::black_box(rayon::broadcast(|_| chains(tier, iterations)));
    let all = flops(threads) / start.elapsed().as_secs_f64() / 1e9;
    FmaPeak {
        per_thread: one,
        all_threads: all,
        threads,
        tier,
    }
}

/// FLOPs of one chain's step: lanes x 2.
fn lane_flops(tier: SimdTier) -> f64 {
    match tier {
        SimdTier::Avx512 => 32.0,
        SimdTier::Avx2Fma => 16.0,
        SimdTier::Baseline => 8.0,
    }
}

/// The chains on `tier`'s registers; returns a sum of their values so none is dead code.
fn chains(tier: SimdTier, iterations: u64) -> f32 {
    #[cfg(target_arch = "x86_64")]
    match tier {
        // SAFETY: the callers pass `gemm_tier` or a tier at most `simd_tier`'s, and neither
        // exceeds what the CPU has.
        SimdTier::Avx512 => return unsafe { x86::avx512(iterations) },
        // SAFETY: as above.
        SimdTier::Avx2Fma => return unsafe { x86::avx2(iterations) },
        SimdTier::Baseline => {}
    }
    let _ = tier;
    let (b, c) = (
        std::hint::black_box(0.999_999_9f32),
        std::hint::black_box(1e-7f32),
    );
    let mut a = std::hint::black_box([[0f32; 4]; CHAINS]);
    for _ in 0..iterations {
        for chain in a.iter_mut() {
            for x in chain.iter_mut() {
                *x = *x * b + c;
            }
        }
    }
    a.iter().flatten().sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::CHAINS;

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn avx2(iterations: u64) -> f32 {
        // Opaque operands: the compiler must not see the chains' values in advance.
        let b = std::hint::black_box(_mm256_set1_ps(0.999_999_9));
        let c = std::hint::black_box(_mm256_set1_ps(1e-7));
        let mut a = std::hint::black_box([_mm256_setzero_ps(); CHAINS]);
        for _ in 0..iterations {
            for x in a.iter_mut() {
                *x = _mm256_fmadd_ps(*x, b, c);
            }
        }
        let mut out = [0f32; 8];
        let sum = a
            .iter()
            .fold(_mm256_setzero_ps(), |s, x| _mm256_add_ps(s, *x));
        // SAFETY: `out` holds the 8 lanes.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), sum) };
        out.iter().sum()
    }

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) fn avx512(iterations: u64) -> f32 {
        let b = std::hint::black_box(_mm512_set1_ps(0.999_999_9));
        let c = std::hint::black_box(_mm512_set1_ps(1e-7));
        let mut a = std::hint::black_box([_mm512_setzero_ps(); CHAINS]);
        for _ in 0..iterations {
            for x in a.iter_mut() {
                *x = _mm512_fmadd_ps(*x, b, c);
            }
        }
        let sum = a
            .iter()
            .fold(_mm512_setzero_ps(), |s, x| _mm512_add_ps(s, *x));
        _mm512_reduce_add_ps(sum)
    }
}

#[cfg(test)]
mod tests {
    use super::super::simd::simd_tier;
    use super::*;

    #[test]
    fn every_tier_runs_every_chain_for_every_iteration() {
        // Each lane follows x <- x b + c from 0, so after n steps it holds
        // c (1 - b^n) / (1 - b), about n c: a tier that ran fewer steps or fewer lanes than
        // its FLOPs count would sum to less. f32 rounding over 1000 steps stays below 1e-4.
        let (b, c) = (0.999_999_9f32 as f64, 1e-7f32 as f64);
        let n = 1000;
        let lane = (0..n).fold(0f64, |x, _| x * b + c);
        for tier in [SimdTier::Baseline, SimdTier::Avx2Fma, SimdTier::Avx512] {
            if tier > simd_tier().max(gemm_tier()) {
                continue;
            }
            let lanes = lane_flops(tier) / 2.0;
            let got = chains(tier, n) as f64 / (lanes * CHAINS as f64);
            assert!(
                (got / lane - 1.0).abs() < 1e-4,
                "{tier:?}: {got} a lane against {lane}"
            );
        }
    }
}
