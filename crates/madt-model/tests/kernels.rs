//! Every fused kernel against the plain candle composition (values and gradients) on random
//! shapes, and against finite differences.

use candle_core::{DType, Device, Tensor, Var};
use madt_model::kernels::{self, reference};
use proptest::prelude::*;

fn max_rel_err(a: &Tensor, b: &Tensor) -> f32 {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(a.len(), b.len());
    // The floor: near-zero results (cancelling sums) are compared in absolute terms.
    let scale = b.iter().fold(1e-2f32, |m, x| m.max(x.abs()));
    a.iter()
        .zip(&b)
        .fold(0.0, |m, (x, y)| m.max((x - y).abs() / scale))
}

/// Runs `f` on the vars, backpropagates `sum(y * r)` for a fixed random `r`, and returns the
/// output and every var's gradient.
fn forward_backward(
    vars: &[Var],
    r: &Tensor,
    f: &dyn Fn(&[Tensor]) -> Tensor,
) -> (Tensor, Vec<Tensor>) {
    let inputs: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let y = f(&inputs);
    let loss = (&y * r).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let g = vars
        .iter()
        .map(|v| {
            grads
                .get(v.as_tensor())
                .expect("every input has a gradient")
                .clone()
        })
        .collect();
    (y, g)
}

fn check_against_reference(
    vars: &[Var],
    fused: &dyn Fn(&[Tensor]) -> Tensor,
    plain: &dyn Fn(&[Tensor]) -> Tensor,
) -> Result<(), TestCaseError> {
    let y0 = fused(
        &vars
            .iter()
            .map(|v| v.as_tensor().clone())
            .collect::<Vec<_>>(),
    );
    let r = var_seeded(y0.dims(), 1.0, 7).as_tensor().clone();
    let (yf, gf) = forward_backward(vars, &r, fused);
    // The composition runs in f64: in f32 its own rounding can exceed the tolerance (a block
    // with a two-wide layer norm was off by 1e-3 in a weight gradient where the fused kernel
    // was within 1e-6 of the f64 value).
    let to_f64 = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
    let vars64: Vec<Var> = vars
        .iter()
        .map(|v| Var::from_tensor(&to_f64(v.as_tensor())).unwrap())
        .collect();
    let (yp, gp) = forward_backward(&vars64, &to_f64(&r), plain);
    let to_f32 = |t: Tensor| t.to_dtype(DType::F32).unwrap();
    let (yp, gp): (Tensor, Vec<Tensor>) = (to_f32(yp), gp.into_iter().map(to_f32).collect());
    prop_assert!(
        max_rel_err(&yf, &yp) < 1e-4,
        "values differ: {}",
        max_rel_err(&yf, &yp)
    );
    for (i, (a, b)) in gf.iter().zip(&gp).enumerate() {
        prop_assert!(
            max_rel_err(a, b) < 2e-4,
            "gradient {i} differs: {}",
            max_rel_err(a, b)
        );
    }
    Ok(())
}

/// Directional finite difference of `sum(f(x) * r)` along a random direction, against the
/// backward's gradient.
fn check_finite_differences(vars: &[Var], f: &dyn Fn(&[Tensor]) -> Tensor) {
    let x: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let r = var_seeded(f(&x).dims(), 1.0, 8).as_tensor().clone();
    let (_, grads) = forward_backward(vars, &r, f);
    let dirs: Vec<Tensor> = x
        .iter()
        .enumerate()
        .map(|(i, t)| var_seeded(t.dims(), 1.0, 9 + i as u64).as_tensor().clone())
        .collect();
    let analytic: f64 = grads
        .iter()
        .zip(&dirs)
        .map(|(g, u)| {
            (g * u)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_dtype(DType::F64)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        })
        .sum();
    let h = 1e-2;
    let at = |sign: f64| -> f64 {
        let shifted: Vec<Tensor> = x
            .iter()
            .zip(&dirs)
            .map(|(t, u)| (t + (u * (sign * h)).unwrap()).unwrap())
            .collect();
        (f(&shifted) * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let numeric = (at(1.0) - at(-1.0)) / (2.0 * h);
    let err = (numeric - analytic).abs() / analytic.abs().max(1.0);
    assert!(
        err < 1e-2,
        "finite differences {numeric} vs backward {analytic}"
    );
}

/// A variable of roughly normal values from a seeded generator, so that proptest can replay a
/// failure (candle's CPU `randn` cannot be seeded).
fn var_seeded(shape: &[usize], scale: f32, seed: u64) -> Var {
    let mut x = seed ^ 0x9E37_79B9_7F4A_7C15;
    let n: usize = shape.iter().product();
    let values: Vec<f32> = (0..n)
        .map(|_| {
            // A centred sum of four uniforms: close enough to a normal for these checks.
            let sum: f32 = (0..4)
                .map(|_| {
                    x = x
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (x >> 40) as f32 / (1u64 << 24) as f32 - 0.5
                })
                .sum();
            sum * 1.7 * scale
        })
        .collect();
    Var::from_tensor(&Tensor::from_vec(values, shape, &Device::Cpu).unwrap()).unwrap()
}

fn var(shape: &[usize], scale: f32) -> Var {
    var_seeded(shape, scale, shape.iter().product::<usize>() as u64)
}

/// The 13 variables of a block test, `[x, ln1 w, b, qkv w, b, proj w, b, ln2 w, b, fc1 w, b,
/// fc2 w, b]`, for `x [b, t, d]` and MLP width `h`.
fn block_vars(b: usize, t: usize, d: usize, h: usize, seed: u64) -> Vec<Var> {
    let shapes: [&[usize]; 13] = [
        &[b, t, d],
        &[d],
        &[d],
        &[3 * d, d],
        &[3 * d],
        &[d, d],
        &[d],
        &[d],
        &[d],
        &[h, d],
        &[h],
        &[d, h],
        &[d],
    ];
    shapes
        .iter()
        .enumerate()
        .map(|(i, s)| var_seeded(s, if i == 0 { 1.0 } else { 0.5 }, seed ^ i as u64))
        .collect()
}

/// The same block composed of the plain reference ops.
fn reference_block(v: &[Tensor], heads: usize) -> Tensor {
    let ln1 = reference::layer_norm(&v[0], &v[1], &v[2], 1e-5).unwrap();
    let qkv = reference::linear(&ln1, &v[3], &v[4]).unwrap();
    let att = reference::causal_attention(&qkv, heads).unwrap();
    let x2 = (&v[0] + reference::linear(&att, &v[5], &v[6]).unwrap()).unwrap();
    let ln2 = reference::layer_norm(&x2, &v[7], &v[8], 1e-5).unwrap();
    let g = reference::gelu(&reference::linear(&ln2, &v[9], &v[10]).unwrap()).unwrap();
    (&x2 + reference::linear(&g, &v[11], &v[12]).unwrap()).unwrap()
}

/// The block weights among [`block_vars`]'s tensors.
fn block_weights(v: &[Tensor]) -> kernels::BlockWeights<'_> {
    kernels::BlockWeights {
        ln1: (&v[1], &v[2]),
        qkv: (&v[3], &v[4]),
        proj: (&v[5], &v[6]),
        ln2: (&v[7], &v[8]),
        fc1: (&v[9], &v[10]),
        fc2: (&v[11], &v[12]),
    }
}

fn fused_block(v: &[Tensor], heads: usize) -> Tensor {
    kernels::transformer_block(&v[0], &block_weights(v), heads, 1e-5).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn block_matches_the_composition(b in 1usize..3, t in 1usize..20, heads in 1usize..3, dh in 1usize..9, h in 1usize..40, seed in any::<u64>()) {
        // Below width 3 the layer norms are degenerate (see layer_norm_matches_the_composition):
        // their gradients are f32 rounding noise in any implementation.
        prop_assume!(heads * dh >= 3);
        check_against_reference(
            &block_vars(b, t, heads * dh, h, seed),
            &|v| fused_block(v, heads),
            &|v| reference_block(v, heads),
        )?;
    }

    #[test]
    fn attention_matches_the_composition(b in 1usize..4, t in 1usize..70, heads in 1usize..4, dh in 1usize..17, seed in any::<u64>()) {
        let qkv = var_seeded(&[b, t, 3 * heads * dh], 1.0, seed);
        check_against_reference(
            &[qkv],
            &|x| kernels::causal_attention(&x[0], heads).unwrap(),
            &|x| reference::causal_attention(&x[0], heads).unwrap(),
        )?;
    }

    #[test]
    fn linear_matches_the_composition(lead in proptest::collection::vec(1usize..9, 1..4), k in 1usize..70, n in 1usize..70, seed in any::<u64>()) {
        let x_shape: Vec<usize> = lead.iter().copied().chain([k]).collect();
        let (x, w, bias) = (var_seeded(&x_shape, 1.0, seed), var_seeded(&[n, k], 0.5, seed ^ 1), var_seeded(&[n], 1.0, seed ^ 2));
        check_against_reference(
            &[x, w, bias],
            &|v| kernels::linear(&v[0], &v[1], &v[2]).unwrap(),
            &|v| reference::linear(&v[0], &v[1], &v[2]).unwrap(),
        )?;
    }

    // d = 2 is degenerate: the normalised output is +-1 whatever x is, so the gradient with
    // respect to x is zero and both implementations return rounding noise.
    #[test]
    fn layer_norm_matches_the_composition(rows in 1usize..70, d in 3usize..130, seed in any::<u64>()) {
        let (x, w, bias) = (var_seeded(&[rows, d], 2.0, seed), var_seeded(&[d], 1.0, seed ^ 1), var_seeded(&[d], 1.0, seed ^ 2));
        check_against_reference(
            &[x, w, bias],
            &|v| kernels::layer_norm(&v[0], &v[1], &v[2], 1e-5).unwrap(),
            &|v| reference::layer_norm(&v[0], &v[1], &v[2], 1e-5).unwrap(),
        )?;
    }

    #[test]
    fn softmax_matches_the_composition(rows in 1usize..50, d in 1usize..70, seed in any::<u64>()) {
        check_against_reference(
            &[var_seeded(&[rows, d], 3.0, seed)],
            &|v| kernels::softmax_last_dim(&v[0]).unwrap(),
            &|v| reference::softmax_last_dim(&v[0]).unwrap(),
        )?;
    }

    #[test]
    fn gelu_matches_the_composition(n in 1usize..20000, seed in any::<u64>()) {
        check_against_reference(
            &[var_seeded(&[n], 3.0, seed)],
            &|v| kernels::gelu(&v[0]).unwrap(),
            &|v| reference::gelu(&v[0]).unwrap(),
        )?;
    }
}

#[test]
fn kernels_match_finite_differences() {
    check_finite_differences(&[var(&[2, 9, 3 * 2 * 4], 1.0)], &|x| {
        kernels::causal_attention(&x[0], 2).unwrap()
    });
    check_finite_differences(
        &[var(&[7, 16], 1.0), var(&[16], 1.0), var(&[16], 1.0)],
        &|v| kernels::layer_norm(&v[0], &v[1], &v[2], 1e-5).unwrap(),
    );
    check_finite_differences(&[var(&[5, 11], 1.0)], &|v| {
        kernels::softmax_last_dim(&v[0]).unwrap()
    });
    check_finite_differences(&[var(&[300], 2.0)], &|v| kernels::gelu(&v[0]).unwrap());
    check_finite_differences(
        &[var(&[3, 5, 12], 1.0), var(&[7, 12], 0.5), var(&[7], 1.0)],
        &|v| kernels::linear(&v[0], &v[1], &v[2]).unwrap(),
    );
    check_finite_differences(&block_vars(2, 7, 8, 12, 3), &|v| fused_block(v, 2));
}

#[test]
fn attention_probs_are_causal_distributions() {
    let qkv = Tensor::randn(0f32, 1.0, (2, 6, 3 * 8), &Device::Cpu).unwrap();
    let p = kernels::attention_probs(&qkv, 2).unwrap();
    assert_eq!(p.dims(), &[2, 2, 6, 6]);
    let rows = p.to_vec3::<f32>().err();
    assert!(rows.is_some(), "4-D");
    let p = p.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for row in 0..2 * 2 * 6 {
        let i = row % 6;
        let r = &p[row * 6..(row + 1) * 6];
        assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        assert!(r[i + 1..].iter().all(|&x| x == 0.0));
    }
}

#[test]
fn bad_inputs_are_errors() {
    let dev = Device::Cpu;
    let x = Tensor::zeros((2, 5, 7), DType::F32, &dev).unwrap();
    assert!(
        kernels::causal_attention(&x, 2).is_err(),
        "7 does not split into q, k, v"
    );
    let x = Tensor::zeros((2, 5, 12), DType::F32, &dev).unwrap();
    assert!(
        kernels::causal_attention(&x, 3).is_err(),
        "d_model 4 does not split into 3 heads"
    );
    let w = Tensor::ones(5, DType::F32, &dev).unwrap();
    assert!(kernels::layer_norm(&x, &w, &w, 1e-5).is_err());
    let empty = Tensor::zeros((2, 0, 12), DType::F32, &dev).unwrap();
    assert!(kernels::causal_attention(&empty, 2).is_err());
    let none = Tensor::zeros((3, 0), DType::F32, &dev).unwrap();
    let w0 = Tensor::zeros(0, DType::F32, &dev).unwrap();
    assert!(kernels::layer_norm(&none, &w0, &w0, 1e-5).is_err());
    let w35 = Tensor::zeros((3, 5), DType::F32, &dev).unwrap();
    let b3 = Tensor::zeros(3, DType::F32, &dev).unwrap();
    assert!(
        kernels::linear(&x, &w35, &b3).is_err(),
        "12 features, weight expects 5"
    );
    let v: Vec<Tensor> = block_vars(1, 3, 4, 8, 1)
        .iter()
        .map(|v| v.as_tensor().clone())
        .collect();
    let w = kernels::BlockWeights {
        fc2: (&v[11], &v[11]),
        ..block_weights(&v)
    };
    assert!(
        kernels::transformer_block(&v[0], &w, 2, 1e-5).is_err(),
        "fc2's bias of the weight's shape"
    );
    assert!(
        kernels::transformer_block(
            &v[0],
            &kernels::BlockWeights {
                fc2: (&v[11], &v[12]),
                ..w
            },
            3,
            1e-5
        )
        .is_err(),
        "3 heads for width 4"
    );
    let fc2_transposed = kernels::BlockWeights {
        fc2: (&v[9], &v[12]),
        ..w
    };
    assert!(
        kernels::transformer_block(&v[0], &fc2_transposed, 2, 1e-5).is_err(),
        "fc2's weight [h, d] where [d, h] is expected"
    );
    let no_width = Tensor::zeros((1, 3, 0), DType::F32, &dev).unwrap();
    assert!(
        kernels::transformer_block(&no_width, &w, 1, 1e-5).is_err(),
        "width 0"
    );
    let x5 = Tensor::zeros((4, 5), DType::F32, &dev).unwrap();
    assert!(
        kernels::linear(&x5, &w35, &w0).is_err(),
        "bias of 0 for 3 outputs"
    );
    assert!(kernels::linear(&x5, &b3, &b3).is_err(), "a 1-D weight");
    assert!(
        kernels::linear(&Tensor::zeros((), DType::F32, &dev).unwrap(), &w35, &b3).is_err(),
        "a scalar input"
    );
    let x64 = Tensor::zeros((2, 3), DType::F64, &dev).unwrap();
    assert!(kernels::softmax_last_dim(&x64).is_err());
}
