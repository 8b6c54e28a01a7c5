//! What lets the kernels' loops use the CPU's vector units: a dispatcher that recompiles a
//! kernel body for AVX2 and FMA and for AVX-512 when the CPU has them, and an `exp` the
//! compiler can vectorise (libm's is a call per element).

/// An instruction-set tier a kernel body is compiled for, narrowest first.
///
/// The kernels run the widest tier the CPU has unless the environment variable
/// [`SIMD_TIER_VAR`] names a narrower one (`baseline`, `avx2` or `avx512`), read once per
/// process: a machine with AVX-512 can then run, and test, the code paths that a machine
/// without it takes. A request wider than the CPU has falls back to the widest it has.
/// gemm's own AVX-512 kernels are chosen at build time by the `avx512-gemm` feature (on by
/// default) and at run time by the CPU; [`gemm_tier`] says which gemm runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SimdTier {
    /// The build's target (x86-64: SSE2, 4 lanes, no fused multiply-add).
    Baseline,
    /// AVX2 with FMA: 8 lanes, fused multiply-add.
    Avx2Fma,
    /// AVX-512 (F, VL, BW, DQ): 16 lanes.
    Avx512,
}

impl SimdTier {
    /// Every tier, narrowest first.
    pub const ALL: [SimdTier; 3] = [SimdTier::Baseline, SimdTier::Avx2Fma, SimdTier::Avx512];

    /// The name [`SIMD_TIER_VAR`] takes for it.
    pub fn name(self) -> &'static str {
        match self {
            SimdTier::Baseline => "baseline",
            SimdTier::Avx2Fma => "avx2",
            SimdTier::Avx512 => "avx512",
        }
    }

    /// The tier a name of [`SimdTier::name`] stands for.
    pub fn from_name(name: &str) -> Option<SimdTier> {
        SimdTier::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Whether this CPU can run it.
    pub fn is_supported(self) -> bool {
        self <= widest_supported()
    }
}

/// The environment variable that caps the kernels' tier.
pub const SIMD_TIER_VAR: &str = "MADT_SIMD";

/// The widest tier this CPU runs.
fn widest_supported() -> SimdTier {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx512f") && has!("avx512vl") && has!("avx512bw") && has!("avx512dq") {
            return SimdTier::Avx512;
        }
        if has!("avx2") && has!("fma") {
            return SimdTier::Avx2Fma;
        }
    }
    SimdTier::Baseline
}

/// The tier the kernels run: the widest the CPU has, capped by [`SIMD_TIER_VAR`].
pub fn simd_tier() -> SimdTier {
    static TIER: std::sync::OnceLock<SimdTier> = std::sync::OnceLock::new();
    *TIER.get_or_init(|| {
        let widest = widest_supported();
        let requested = std::env::var(SIMD_TIER_VAR).ok();
        resolve_tier(requested.as_deref(), widest).unwrap_or_else(|name| {
            // A kernel cannot return an error; say it once and run the default.
            eprintln!(
                "madt-model: {SIMD_TIER_VAR}={name:?} is not one of baseline, avx2, avx512; \
                 the kernels run {}",
                widest.name()
            );
            widest
        })
    })
}

/// The tier that a request (the value of [`SIMD_TIER_VAR`], if set) gives on a CPU whose
/// widest tier is `widest`: the request capped at `widest`, or the request itself as the
/// error when it names no tier.
fn resolve_tier(requested: Option<&str>, widest: SimdTier) -> Result<SimdTier, String> {
    match requested {
        None => Ok(widest),
        Some(name) => SimdTier::from_name(name.trim())
            .map(|asked| asked.min(widest))
            .ok_or_else(|| name.to_string()),
    }
}

/// The tier gemm's f32 kernels run (gemm picks its own at run time: AVX-512 where the CPU has
/// `avx512f` and the `avx512-gemm` feature is on, else FMA where the CPU has it).
pub fn gemm_tier() -> SimdTier {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if cfg!(feature = "avx512-gemm") && has!("avx512f") {
            return SimdTier::Avx512;
        }
        if has!("fma") {
            return SimdTier::Avx2Fma;
        }
    }
    SimdTier::Baseline
}

/// Defines a function whose body is compiled three times, as built, for AVX2 and FMA, and for
/// AVX-512, and runs the one [`simd_tier`] picks.
///
/// The build targets baseline x86-64 (SSE2: 4-wide vectors, no fused multiply-add) so that
/// its binaries run anywhere. AVX-512 doubles the lanes again for the element-wise kernels
/// (GELU, layer norm, the softmax's `exp`); its target features are stable since Rust 1.89.
/// Helpers the body calls are `#[inline(always)]` so that they are compiled with it. (A
/// closure handed to a `#[target_feature]` function is not enough: it is called from both
/// paths, so the compiler keeps one copy, without the features.)
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512bw,avx512dq,avx2,fma")]
                fn avx512($($arg: $ty),*) $body
                #[target_feature(enable = "avx2,fma")]
                fn avx2_fma($($arg: $ty),*) $body
                match $crate::kernels::simd_tier() {
                    // SAFETY: `simd_tier` never exceeds what the CPU has (every AVX-512 CPU
                    // also has AVX2 and FMA).
                    $crate::kernels::SimdTier::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::kernels::SimdTier::Avx2Fma => return unsafe { avx2_fma($($arg),*) },
                    $crate::kernels::SimdTier::Baseline => {}
                }
            }
            $body
        }
    };
}
pub(super) use multiversion;

/// `e^x` in f32 to about 2 ulp, branch-free so that loops over it vectorise: Cody-Waite
/// reduction `x = n ln2 + r`, `|r| <= ln2 / 2`, Cephes' degree-6 polynomial for `e^r`, and
/// `2^n` built in the exponent bits. Underflows to exactly 0 below -87.3 (so `e^-inf = 0`);
/// inputs above 88.3 are clamped there (the kernels call it on `x <= 0`).
#[inline(always)]
pub(super) fn exp(x: f32) -> f32 {
    exp_lanes([x])[0]
}

/// [`exp`] of `L` values, the same bits, computed stage by stage: each step of the chain is
/// applied to every lane before the next, so that a block's vectors run side by side (one
/// `exp` is a chain of a dozen dependent operations that leaves the FMA units waiting on
/// their latency). Every step is a fused multiply-add: one rounding instead of two, and half
/// the latency (on a tier without FMA, `mul_add` is libm's correctly rounded `fmaf`: the
/// same bits again).
#[inline(always)]
pub(super) fn exp_lanes<const L: usize>(x: [f32; L]) -> [f32; L] {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const P: [f32; 6] = [
        1.987_569_1e-4,
        1.398_2e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        0.166_666_65,
        0.5,
    ];
    // 2^n from the exponent bits. n + 127 is read off the mantissa of 2^23 + n + 127 rather
    // than by `as i32`, whose saturating conversion the compiler does one lane at a time.
    // The `min` keeps the exponent field finite at the clamp's upper edge.
    const TWO_23: f32 = 8_388_608.0;
    let (mut n, mut r) = ([0f32; L], [0f32; L]);
    for i in 0..L {
        let c = x[i].clamp(-87.3, 88.3);
        n[i] = c.mul_add(LOG2_E, 0.5).floor();
        r[i] = n[i].mul_add(-LN2_LO, n[i].mul_add(-LN2_HI, c));
    }
    let mut p = [P[0]; L];
    for &c in &P[1..] {
        for i in 0..L {
            p[i] = p[i].mul_add(r[i], c);
        }
    }
    let mut out = [0f32; L];
    for i in 0..L {
        let e = (p[i] * r[i]).mul_add(r[i], r[i]) + 1.0;
        let biased = (n[i].min(127.0) + (TWO_23 + 127.0)).to_bits() - TWO_23.to_bits();
        let scale = f32::from_bits(biased << 23);
        out[i] = if x[i] < -87.3 { 0.0 } else { e * scale };
    }
    out
}

/// The logistic function `1 / (1 + e^-x)` on [`exp`]: about 6 unit roundoffs of relative
/// error (the exponential's 4, the sum's and the division's), exactly 1 above 87.3 and
/// vanishing (through the subnormals) below -88.3.
#[inline(always)]
pub(super) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// `tanh x` to about 6 unit roundoffs of relative error, branch-free so that loops over it
/// vectorise: Cephes' `tanhf`, an odd polynomial below `|x| = 0.625` (where `1 - 2 / (e^2x +
/// 1)` would cancel) and the exponential form above it.
#[inline(always)]
pub(super) fn tanh(x: f32) -> f32 {
    let a = x.abs();
    let z = x * x;
    let small = ((((-5.704_988_7e-3 * z + 2.063_909e-2) * z - 5.373_971_6e-2) * z + 0.133_314_42)
        * z
        - 0.333_332_8)
        * z
        * x
        + x;
    let large = (1.0 - 2.0 / (exp(2.0 * a) + 1.0)).copysign(x);
    if a < 0.625 { small } else { large }
}

#[cfg(test)]
mod tests {
    /// [`super::sigmoid`] and [`super::tanh`] against f64 over a grid of their whole range,
    /// in units of the result's roundoff.
    #[test]
    fn sigmoid_and_tanh_match_f64() {
        let u = f64::from(f32::EPSILON) / 2.0;
        let mut x = -30.0f32;
        while x <= 30.0 {
            let (s, t) = (super::sigmoid(x), super::tanh(x));
            let xs = f64::from(x);
            let (s64, t64) = (1.0 / (1.0 + (-xs).exp()), xs.tanh());
            assert!(
                (f64::from(s) - s64).abs() <= 6.0 * u * s64,
                "sigmoid({x}) = {s}, not {s64}"
            );
            assert!(
                (f64::from(t) - t64).abs() <= 6.0 * u * t64.abs(),
                "tanh({x}) = {t}, not {t64}"
            );
            x += 0.001_37;
        }
        assert_eq!(super::tanh(0.0), 0.0);
        assert_eq!(super::tanh(100.0), 1.0);
        assert_eq!(super::tanh(-100.0), -1.0);
        assert_eq!(super::sigmoid(100.0), 1.0);
    }

    #[test]
    fn exp_matches_libm() {
        let mut worst = 0f32;
        for i in -873_000..=883_000 {
            let x = i as f32 * 1e-4;
            let (a, b) = (super::exp(x), x.exp());
            worst = worst.max((a - b).abs() / b);
        }
        assert!(worst < 3e-7, "max relative error {worst}");
        assert_eq!(super::exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(super::exp(-100.0), 0.0);
        assert_eq!(super::exp(0.0), 1.0);
    }

    super::multiversion! {
        fn scaled_sum(alpha: f32, x: &[f32], out: &mut f32) {
            *out = x.iter().map(|v| alpha * v).sum();
        }
    }

    #[test]
    fn tiers_are_named_and_ordered() {
        use super::SimdTier;
        for tier in SimdTier::ALL {
            assert_eq!(SimdTier::from_name(tier.name()), Some(tier));
        }
        assert_eq!(SimdTier::from_name("sse4"), None);
        assert!(SimdTier::Baseline.is_supported());
        assert!(super::simd_tier().is_supported());
        assert!(SimdTier::Baseline < SimdTier::Avx2Fma && SimdTier::Avx2Fma < SimdTier::Avx512);
    }

    #[test]
    fn a_request_is_capped_at_the_cpu_and_a_bad_one_refused() {
        use super::{SimdTier::*, resolve_tier};
        assert_eq!(resolve_tier(None, Avx2Fma), Ok(Avx2Fma));
        assert_eq!(resolve_tier(Some("baseline"), Avx512), Ok(Baseline));
        assert_eq!(resolve_tier(Some(" avx2\n"), Avx512), Ok(Avx2Fma));
        assert_eq!(
            resolve_tier(Some("avx512"), Avx2Fma),
            Ok(Avx2Fma),
            "wider than the CPU"
        );
        assert_eq!(resolve_tier(Some("AVX2"), Avx512), Err("AVX2".into()));
        assert_eq!(resolve_tier(Some(""), Baseline), Err("".into()));
    }

    #[test]
    fn multiversion_runs_the_body() {
        let v: Vec<f32> = (0..100).map(|i| i as f32).collect();
        let mut out = 0.0;
        scaled_sum(2.0, &v, &mut out);
        assert_eq!(out, 9900.0);
    }
}
