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

/// `out[c] = sum_r w[r] rows[r * stride + c]`: a vector-matrix product, `w` times the
/// `w.len() x out.len()` matrix whose rows start `stride` apart.
///
/// The columns go in blocks held in registers for the whole sum (an `axpy` per row instead
/// would store and reload `out` once per row, a chain through memory), with two independent
/// accumulators per block so that additions overlap.
#[inline(always)]
pub(super) fn weighted_rows(w: &[f32], rows: &[f32], stride: usize, out: &mut [f32]) {
    #[inline(always)]
    fn block<const B: usize>(w: &[f32], rows: &[f32], stride: usize, c: usize, out: &mut [f32]) {
        let (mut even, mut odd) = ([0f32; B], [0f32; B]);
        let pairs = w.len() / 2;
        for r in 0..pairs {
            let (a, b) = (
                &rows[2 * r * stride + c..][..B],
                &rows[(2 * r + 1) * stride + c..][..B],
            );
            for l in 0..B {
                even[l] += w[2 * r] * a[l];
                odd[l] += w[2 * r + 1] * b[l];
            }
        }
        if w.len() % 2 == 1 {
            let r = w.len() - 1;
            let a = &rows[r * stride + c..][..B];
            for l in 0..B {
                even[l] += w[r] * a[l];
            }
        }
        for l in 0..B {
            out[c + l] = even[l] + odd[l];
        }
    }
    let n = out.len();
    let mut c = 0;
    while c + 16 <= n {
        block::<16>(w, rows, stride, c, out);
        c += 16;
    }
    if c + 8 <= n {
        block::<8>(w, rows, stride, c, out);
        c += 8;
    }
    for c in c..n {
        out[c] = w
            .iter()
            .enumerate()
            .map(|(r, &wr)| wr * rows[r * stride + c])
            .sum();
    }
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

    #[test]
    fn weighted_rows_is_a_vector_matrix_product() {
        for (r, n, stride) in [
            (1, 1, 1),
            (3, 7, 9),
            (4, 16, 16),
            (5, 25, 30),
            (8, 40, 40),
            (0, 5, 5),
        ] {
            let w: Vec<f32> = (0..r).map(|i| 0.5 + i as f32).collect();
            let rows: Vec<f32> = (0..r * stride).map(|i| (i % 13) as f32 - 6.0).collect();
            let mut out = vec![f32::NAN; n];
            super::weighted_rows(&w, &rows, stride, &mut out);
            for (c, &o) in out.iter().enumerate() {
                let want: f32 = (0..r).map(|i| w[i] * rows[i * stride + c]).sum();
                assert!(
                    (o - want).abs() < 1e-4,
                    "r {r} n {n} column {c}: {o} vs {want}"
                );
            }
        }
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
