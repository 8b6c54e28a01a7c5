//! What lets the kernels' loops use the CPU's vector units: a dispatcher that recompiles a
//! kernel body for AVX2 and FMA and for AVX-512 when the CPU has them, and an `exp` the
//! compiler can vectorise (libm's is a call per element).

/// Defines a function whose body is compiled three times, as built, for AVX2 and FMA, and for
/// AVX-512, the widest the CPU has chosen at run time.
///
/// The build targets baseline x86-64 (SSE2: 4-wide vectors, no fused multiply-add) so that
/// its binaries run anywhere. AVX-512 doubles the lanes again for the element-wise kernels
/// (GELU, layer norm, the softmax's `exp`); its target features are stable since Rust 1.89.
/// Helpers the body calls are `#[inline(always)]` so that they are compiled with it. (A closure handed to a `#[target_feature]` function is not enough: it is
/// called from both paths, so the compiler keeps one copy, without the features.)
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
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512dq")
                {
                    // SAFETY: the CPU has the features `avx512` is compiled for (every
                    // AVX-512 CPU also has AVX2 and FMA).
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU has the features `avx2_fma` is compiled for.
                    return unsafe { avx2_fma($($arg),*) };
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
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let underflow = x < -87.3;
    let x = x.clamp(-87.3, 88.3);
    let n = (x * LOG2_E + 0.5).floor();
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = [
        1.987_569_1e-4,
        1.398_2e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        0.166_666_65,
        0.5,
    ]
    .iter()
    .fold(0.0, |acc, &c| acc * r + c);
    let e = p * r * r + r + 1.0;
    // 2^n from the exponent bits. n + 127 is read off the mantissa of 2^23 + n + 127 rather
    // than by `as i32`, whose saturating conversion the compiler does one lane at a time.
    // The `min` keeps the exponent field finite at the clamp's upper edge.
    const TWO_23: f32 = 8_388_608.0;
    let biased = (n.min(127.0) + (TWO_23 + 127.0)).to_bits() - TWO_23.to_bits();
    let scale = f32::from_bits(biased << 23);
    if underflow { 0.0 } else { e * scale }
}

#[cfg(test)]
mod tests {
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
    fn multiversion_runs_the_body() {
        let v: Vec<f32> = (0..100).map(|i| i as f32).collect();
        let mut out = 0.0;
        scaled_sum(2.0, &v, &mut out);
        assert_eq!(out, 9900.0);
    }
}
