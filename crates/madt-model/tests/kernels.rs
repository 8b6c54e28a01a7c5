//! Every fused kernel against the plain candle composition (values and gradients) on random
//! shapes, and against finite differences.

use candle_core::{D, DType, Device, Tensor, Var};
use madt_model::kernels::{self, reference};
use proptest::prelude::*;

/// The unit roundoff of f32.
const U: f64 = f32::EPSILON as f64 / 2.0;

/// The tolerance of a check: how long the chain of reductions behind its results is.
///
/// A sum of `n` terms computed in floating point is within `gamma_n * sum |terms|` of the exact
/// sum, `gamma_n = n u / (1 - n u)` (Higham, *Accuracy and Stability of Numerical Algorithms*,
/// 2nd ed., 3.1), whatever the order or the vector width. A kernel is a chain of such
/// reductions whose inputs already carry the errors of the previous ones; `n` is the sum of the
/// lengths of every reduction in the kernel's forward and backward, so `gamma_n` covers the
/// whole chain to first order. Each element must lie within `gamma_n` times its magnitude of
/// the exact (f64) result, the magnitude being the sum of the absolute values of every term
/// behind it ([`Magnitudes`]), carried through the chain: the error bound's own shape, so that
/// a sum that cancels is judged by its terms and not by its small result.
struct Tolerance {
    n: usize,
}

impl Tolerance {
    fn gamma(&self) -> f64 {
        let nu = self.n as f64 * U;
        nu / (1.0 - nu)
    }
}

/// Per input of a check, the magnitude of the terms behind its gradient, from the f64
/// reference's inputs and the upstream gradient `r`.
type Magnitudes<'a> = &'a dyn Fn(&[Var], &Tensor) -> Vec<Tensor>;

fn abs(t: &Tensor) -> Tensor {
    t.abs().unwrap()
}

/// `sum over rows` of `t [.., n]`: `[n]`.
fn row_sum(t: &Tensor) -> Tensor {
    t.flatten_to(t.rank() - 2).unwrap().sum(0).unwrap()
}

/// A linear layer `y = x W^T + b`'s backward, in magnitudes: `|dy| |W|` for the input and the
/// sums over rows `|dy|^T |x|` and `sum |dy|` for the weight and the bias, given the upstream
/// gradient's magnitude `dy`.
fn linear_magnitudes(x: &Tensor, w: &Tensor, dy: &Tensor) -> [Tensor; 3] {
    let rows = |t: &Tensor| t.flatten_to(t.rank() - 2).unwrap();
    [
        dy.broadcast_matmul(&abs(w)).unwrap(),
        rows(dy).t().unwrap().matmul(&rows(&abs(x))).unwrap(),
        row_sum(dy),
    ]
}

/// A layer norm's backward in magnitudes, given the upstream gradient's magnitude `dy`:
/// `dx = (g - mean g - xhat mean(g xhat)) / sigma` with `g = w dy`, and the sums over rows
/// `sum dy xhat`, `sum dy` for the scale and shift. `xhat`'s own error is relative to
/// `(|x| + mean |x|) / sigma` (the cancellation in `x - mean`), so that stands for `|xhat|`.
fn layer_norm_magnitudes(x: &Tensor, w: &Tensor, dy: &Tensor, eps: f64) -> [Tensor; 3] {
    let (xhat, sigma) = normalised_magnitude(x, eps);
    let mean = |t: &Tensor| t.mean_keepdim(D::Minus1).unwrap();
    let g = dy.broadcast_mul(&abs(w)).unwrap();
    let gx = (&g * &xhat).unwrap();
    let dx = (g.broadcast_add(&mean(&g)).unwrap() + xhat.broadcast_mul(&mean(&gx)).unwrap())
        .unwrap()
        .broadcast_div(&sigma)
        .unwrap();
    [dx, row_sum(&(dy * &xhat).unwrap()), row_sum(dy)]
}

/// `|x - mean| + mean |x|` over `sigma`, the magnitude of a layer norm's normalised input
/// with its error (the cancellation in `x - mean`), and `sigma = sqrt(var + eps)`.
fn normalised_magnitude(x: &Tensor, eps: f64) -> (Tensor, Tensor) {
    let xc = x
        .broadcast_sub(&x.mean_keepdim(D::Minus1).unwrap())
        .unwrap();
    let sigma = (xc.sqr().unwrap().mean_keepdim(D::Minus1).unwrap() + eps)
        .unwrap()
        .sqrt()
        .unwrap();
    let offset = abs(x).mean_keepdim(D::Minus1).unwrap();
    let xhat = abs(&xc)
        .broadcast_add(&offset)
        .unwrap()
        .broadcast_div(&sigma)
        .unwrap();
    (xhat, sigma)
}

/// A layer norm's output `w xhat + b` in magnitudes.
fn layer_norm_forward_magnitude(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Tensor {
    normalised_magnitude(x, eps)
        .0
        .broadcast_mul(&abs(w))
        .unwrap()
        .broadcast_add(&abs(b))
        .unwrap()
}

/// A linear layer's output `x W^T + b` in magnitudes, for `x`'s magnitude.
fn linear_forward_magnitude(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
    x.broadcast_matmul(&abs(w).t().unwrap())
        .unwrap()
        .broadcast_add(&abs(b))
        .unwrap()
}

/// A softmax's backward `dx = p (dy - sum p dy)` in magnitudes: `p (|dy| + sum p |dy|)`.
fn softmax_magnitude(p: &Tensor, dy: &Tensor) -> Tensor {
    let s = (p * dy).unwrap().sum_keepdim(D::Minus1).unwrap();
    (p * dy.broadcast_add(&s).unwrap()).unwrap()
}

/// GELU's backward `dx = dy (cdf(x) + x pdf(x))` in magnitudes. The kernel forms the cdf as
/// `(1 + erf(x / sqrt 2)) / 2`, a sum whose terms are `1` and `|erf|`: where the cdf is tiny
/// (large negative x) its error is still `u`, not `u cdf`. So `dy ((1 + |erf|) / 2 + |x| pdf)`.
fn gelu_magnitude(x: &Tensor, dy: &Tensor) -> Tensor {
    let pdf = ((x.sqr().unwrap() * -0.5).unwrap().exp().unwrap()
        / (2.0 * std::f64::consts::PI).sqrt())
    .unwrap();
    let cdf_terms = ((x / 2f64.sqrt()).unwrap().erf().unwrap().abs().unwrap() * 0.5).unwrap() + 0.5;
    (dy * (cdf_terms.unwrap() + (abs(x) * pdf).unwrap()).unwrap()).unwrap()
}

/// Part `i` (0: q, 1: k, 2: v) of packed `[b, t, 3d]` as heads `[b, heads, t, dh]`.
fn heads_of(qkv: &Tensor, i: usize, heads: usize) -> Tensor {
    let (b, t, d3) = qkv.dims3().unwrap();
    let d = d3 / 3;
    qkv.narrow(2, i * d, d)
        .unwrap()
        .reshape((b, t, heads, d / heads))
        .unwrap()
        .transpose(1, 2)
        .unwrap()
        .contiguous()
        .unwrap()
}

/// Heads `[b, heads, t, dh]` back as `[b, t, d]`.
fn merge_heads(x: &Tensor) -> Tensor {
    let (b, heads, t, dh) = x.dims4().unwrap();
    x.transpose(1, 2)
        .unwrap()
        .reshape((b, t, heads * dh))
        .unwrap()
}

/// The causal attention probabilities `[b, heads, t, t]` of packed f64 `[q | k | v]`.
fn attention_probs64(qkv: &Tensor, heads: usize) -> Tensor {
    let t = qkv.dim(1).unwrap();
    let dh = qkv.dim(2).unwrap() / 3 / heads;
    let (q, k) = (heads_of(qkv, 0, heads), heads_of(qkv, 1, heads));
    let scores = (q.matmul(&k.t().unwrap()).unwrap() / (dh as f64).sqrt()).unwrap();
    let mask: Vec<f64> = (0..t)
        .flat_map(|i| (0..t).map(move |j| if j <= i { 0.0 } else { f64::NEG_INFINITY }))
        .collect();
    let mask = Tensor::from_vec(mask, (t, t), qkv.device()).unwrap();
    reference::softmax_last_dim(&scores.broadcast_add(&mask).unwrap()).unwrap()
}

/// Causal attention's backward on packed `[q | k | v]` in magnitudes, given the output
/// gradient's magnitude `dout`: `dv = P^T dO`, `dP = dO |v|^T`, the softmax's, then
/// `dq = dS |k| / sqrt(dh)` and `dk = dS^T |q| / sqrt(dh)`; `qkv_mag` is the magnitude of
/// `qkv` (with the error it carries), `qkv` its exact value (for the probabilities).
fn attention_magnitude(qkv: &Tensor, qkv_mag: &Tensor, heads: usize, dout: &Tensor) -> Tensor {
    let dh = qkv.dim(2).unwrap() / 3 / heads;
    let scale = (dh as f64).sqrt();
    let p = attention_probs64(qkv, heads);
    let [q, k, v] = [0, 1, 2].map(|i| heads_of(qkv_mag, i, heads));
    let dout = heads_of(&Tensor::cat(&[dout, dout, dout], 2).unwrap(), 0, heads);
    let dv = p.t().unwrap().matmul(&dout).unwrap();
    let dp = dout.matmul(&v.t().unwrap()).unwrap();
    let ds = softmax_magnitude(&p, &dp);
    let dq = (ds.matmul(&k).unwrap() / scale).unwrap();
    let dk = (ds.t().unwrap().matmul(&q).unwrap() / scale).unwrap();
    Tensor::cat(&[merge_heads(&dq), merge_heads(&dk), merge_heads(&dv)], 2).unwrap()
}

/// The worst `|fused - exact| / (gamma_n magnitude)` over a tensor's elements: at most 1 holds.
fn bound_ratio(fused: &Tensor, exact: &Tensor, magnitude: &Tensor, gamma: f64) -> f64 {
    let f = fused.to_dtype(DType::F64).unwrap();
    let err = (f - exact).unwrap().abs().unwrap();
    // An exactly zero magnitude (nothing summed) leaves no room for any error.
    let bound = magnitude
        .broadcast_as(exact.shape())
        .unwrap()
        .affine(gamma, 0.0)
        .unwrap();
    let err = err.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let bound = bound.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    err.iter().zip(&bound).fold(0.0, |m, (e, b)| {
        m.max(if *b > 0.0 {
            e / b
        } else if *e > 0.0 {
            f64::INFINITY
        } else {
            0.0
        })
    })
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

/// The fused kernel's output and gradients against the plain composition's in f64, each
/// element within the tolerance's `gamma_n` times its magnitude.
fn check_against_reference(
    vars: &[Var],
    fused: &dyn Fn(&[Tensor]) -> Tensor,
    plain: &dyn Fn(&[Tensor]) -> Tensor,
    tolerance: Tolerance,
    magnitudes: Magnitudes,
) -> Result<(), TestCaseError> {
    let y0 = fused(
        &vars
            .iter()
            .map(|v| v.as_tensor().clone())
            .collect::<Vec<_>>(),
    );
    let r = var_seeded(y0.dims(), 1.0, 7).as_tensor().clone();
    let (yf, gf) = forward_backward(vars, &r, fused);
    // The composition runs in f64: the exact result, for f32 inputs, to far below f32's
    // rounding.
    let to_f64 = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
    let vars64: Vec<Var> = vars
        .iter()
        .map(|v| Var::from_tensor(&to_f64(v.as_tensor())).unwrap())
        .collect();
    let r64 = to_f64(&r);
    let (yp, gp) = forward_backward(&vars64, &r64, plain);
    let gamma = tolerance.gamma();
    // The output's magnitude: its largest exact value (the outputs are not sums over rows).
    let ratio = bound_ratio(&yf, &yp, &abs(&yp).max_all().unwrap(), gamma);
    report_ratio("values", ratio);
    prop_assert!(ratio <= 1.0, "values: {ratio} times the bound");
    let magnitudes = magnitudes(&vars64, &r64);
    assert_eq!(magnitudes.len(), vars.len(), "a magnitude per input");
    for (i, ((a, b), m)) in gf.iter().zip(&gp).zip(&magnitudes).enumerate() {
        let ratio = bound_ratio(a, b, m, gamma);
        report_ratio(&format!("gradient-{i}"), ratio);
        prop_assert!(ratio <= 1.0, "gradient {i}: {ratio} times the bound");
    }
    Ok(())
}

/// With `KERNEL_BOUND_REPORT` set, one line per checked tensor, `bound <test> <tensor>
/// <ratio>`: how much of its bound each case used (scripts/kernel-bounds.sh summarises them).
fn report_ratio(tensor: &str, ratio: f64) {
    if std::env::var_os("KERNEL_BOUND_REPORT").is_some() {
        let test = std::thread::current().name().unwrap_or("?").to_string();
        eprintln!("bound {test} {tensor} {ratio:e}");
    }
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

/// The intermediates of [`reference_block`] that its backward reads.
struct BlockTrace {
    qkv: Tensor,
    x2: Tensor,
    z: Tensor,
}

/// The same block composed of the plain reference ops, and its intermediates.
fn traced_reference_block(v: &[Tensor], heads: usize) -> (Tensor, BlockTrace) {
    let h1 = reference::layer_norm(&v[0], &v[1], &v[2], 1e-5).unwrap();
    let qkv = reference::linear(&h1, &v[3], &v[4]).unwrap();
    let att = reference::causal_attention(&qkv, heads).unwrap();
    let x2 = (&v[0] + reference::linear(&att, &v[5], &v[6]).unwrap()).unwrap();
    let h2 = reference::layer_norm(&x2, &v[7], &v[8], 1e-5).unwrap();
    let z = reference::linear(&h2, &v[9], &v[10]).unwrap();
    let g = reference::gelu(&z).unwrap();
    let y = (&x2 + reference::linear(&g, &v[11], &v[12]).unwrap()).unwrap();
    (y, BlockTrace { qkv, x2, z })
}

fn reference_block(v: &[Tensor], heads: usize) -> Tensor {
    traced_reference_block(v, heads).0
}

/// The magnitudes behind a block's input and parameter gradients: its backward in
/// magnitudes, from the output's upstream gradient through the MLP, the second layer norm,
/// the attention and the first layer norm, the residual paths adding theirs.
fn block_magnitudes(vars: &[Var], r: &Tensor, heads: usize) -> Vec<Tensor> {
    let v: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let (_, t) = traced_reference_block(&v, heads);
    // Forward, the magnitudes of the intermediates the parameters' gradients multiply.
    let h1 = layer_norm_forward_magnitude(&v[0], &v[1], &v[2], 1e-5);
    let qkv = linear_forward_magnitude(&h1, &v[3], &v[4]);
    let probs = attention_probs64(&t.qkv, heads);
    let att = merge_heads(&probs.matmul(&heads_of(&qkv, 2, heads)).unwrap());
    let h2 = layer_norm_forward_magnitude(&t.x2, &v[7], &v[8], 1e-5);
    let z = linear_forward_magnitude(&h2, &v[9], &v[10]);
    let g = gelu_magnitude(&t.z, &z);
    // Backward.
    let dy = abs(r);
    let [dg, fc2_w, fc2_b] = linear_magnitudes(&g, &v[11], &dy);
    let dz = gelu_magnitude(&t.z, &dg);
    let [dh2, fc1_w, fc1_b] = linear_magnitudes(&h2, &v[9], &dz);
    let [dx2_ln, ln2_w, ln2_b] = layer_norm_magnitudes(&t.x2, &v[7], &dh2, 1e-5);
    let dx2 = (&dy + dx2_ln).unwrap();
    let [datt, proj_w, proj_b] = linear_magnitudes(&att, &v[5], &dx2);
    let dqkv = attention_magnitude(&t.qkv, &qkv, heads, &datt);
    let [dh1, qkv_w, qkv_b] = linear_magnitudes(&h1, &v[3], &dqkv);
    let [dx_ln, ln1_w, ln1_b] = layer_norm_magnitudes(&v[0], &v[1], &dh1, 1e-5);
    let dx = (dx2 + dx_ln).unwrap();
    [
        dx, ln1_w, ln1_b, qkv_w, qkv_b, proj_w, proj_b, ln2_w, ln2_b, fc1_w, fc1_b, fc2_w, fc2_b,
    ]
    .into()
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

fn fused_block_at(v: &[Tensor], heads: usize, queries: &[usize]) -> Tensor {
    kernels::transformer_block_at(&v[0], &block_weights(v), heads, 1e-5, queries).unwrap()
}

/// The block's tokens at `queries` of `b x t` (`heads x dh` wide, MLP width `h`) against the
/// whole composition's rows there.
fn check_block_at(
    b: usize,
    t: usize,
    queries: &[usize],
    (heads, dh, h): (usize, usize, usize),
    seed: u64,
) -> Result<(), TestCaseError> {
    check_against_reference(
        &block_vars(b, t, heads * dh, h, seed),
        &|v| fused_block_at(v, heads, queries),
        &|v| tokens_at(&reference_block(v, heads), queries),
        block_tolerance(b, t, heads, dh, h),
        &|v, r| block_magnitudes(v, &spread_to(r, queries, t), heads),
    )
}

/// The tokens at `queries` of `[b, t, d]`.
fn tokens_at(x: &Tensor, queries: &[usize]) -> Tensor {
    tokens_at_dim(x, 1, queries)
}

/// The rows at `queries` of `x` along `dim`.
fn tokens_at_dim(x: &Tensor, dim: usize, queries: &[usize]) -> Tensor {
    let index: Vec<u32> = queries.iter().map(|&i| i as u32).collect();
    x.index_select(&Tensor::new(index, x.device()).unwrap(), dim)
        .unwrap()
}

/// An upstream gradient of the tokens at `queries` `[b, q, d]` as one of every token
/// `[b, t, d]` (zero elsewhere): the whole op's backward in magnitudes then is theirs.
fn spread_to(r: &Tensor, queries: &[usize], t: usize) -> Tensor {
    let (b, _, d) = r.dims3().unwrap();
    let zero = Tensor::zeros((b, 1, d), r.dtype(), r.device()).unwrap();
    let rows: Vec<Tensor> = (0..t)
        .map(|i| match queries.iter().position(|&p| p == i) {
            Some(r_at) => r.narrow(1, r_at, 1).unwrap(),
            None => zero.clone(),
        })
        .collect();
    Tensor::cat(&rows, 1).unwrap()
}

/// The query positions among `t` tokens that `mask`'s bits pick (bit `i % 64` for token
/// `i`), the last token when it picks none: any set a caller may pass, adjacent or not.
fn queries_of(mask: u64, t: usize) -> Vec<usize> {
    let at: Vec<usize> = (0..t).filter(|i| mask >> (i % 64) & 1 == 1).collect();
    if at.is_empty() { vec![t - 1] } else { at }
}

/// Query positions of three kinds: every token (`kind` 0), the last tokens as the decoder and
/// the last-step forward ask for them (1: as many as `mask` says), or any set ([`queries_of`]).
fn queries_of_kind(kind: usize, mask: u64, t: usize) -> Vec<usize> {
    match kind {
        0 => (0..t).collect(),
        1 => (t - 1 - (mask as usize) % t..t).collect(),
        _ => queries_of(mask, t),
    }
}

/// The tolerance of a block of width `d = heads dh` and MLP width `h` over `b x t` tokens.
/// Forward: the layer norms' mean and variance (2d each), the QKV, projection and fc1 products
/// (d each), the scores (dh), the softmax's sum and the weighted values (t each), fc2 (h), and
/// the GELU (`GELU_ROUNDINGS`). Backward, before the sum over rows: fc2's
/// and fc1's input gradients (d, h), the GELU's derivative (`GELU_ROUNDINGS`), the layer norms' two means
/// (2d each), the projection's and QKV's input gradients (d, 3d), the attention's
/// probabilities' gradient (dh) and its four sums over tokens (4t). Then the parameters' sum
/// over the `b t` rows.
fn block_tolerance(b: usize, t: usize, heads: usize, dh: usize, h: usize) -> Tolerance {
    let d = heads * dh;
    let forward = 7 * d + dh + 2 * t + h + 16;
    let backward = 9 * d + dh + 4 * t + h + 16;
    Tolerance {
        n: forward + backward + b * t,
    }
}

/// What the fused MLP computed: the output, the gradients of `sum(y * r)` with respect to
/// every weight and bias, and per hidden layer where its ReLU was on (f64 0/1).
struct FusedMlpRun {
    y: Tensor,
    grads: Vec<Tensor>,
    on: Vec<Tensor>,
}

/// The fused MLP `[in, h.., out]` on `x` and the layers' `(W, b)`.
fn fused_mlp_run(x: &Tensor, layers: &[(Tensor, Tensor)], r: &Tensor) -> FusedMlpRun {
    let (rows, d_in) = x.dims2().unwrap();
    let mut dims = vec![d_in];
    dims.extend(layers.iter().map(|(w, _)| w.dim(0).unwrap()));
    let mut net = kernels::fused_mlp(&dims).unwrap();
    for (l, (w, b)) in layers.iter().enumerate() {
        let (wr, br) = net.layer_ranges(l);
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        net.params_mut()[wr].copy_from_slice(&flat(w));
        net.params_mut()[br].copy_from_slice(&flat(b));
    }
    let out = *dims.last().unwrap();
    let mut tape = kernels::MlpTape::default();
    let mut y = vec![0f32; rows * out];
    let x = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    net.forward(&x, &mut tape, &mut y).unwrap();
    let mut grads = vec![0f32; net.n_params()];
    let r = r.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    net.backward(&mut tape, &r, &mut grads).unwrap();
    let dev = Device::Cpu;
    let mut g = Vec::new();
    for (l, (w, b)) in layers.iter().enumerate() {
        let (wr, br) = net.layer_ranges(l);
        g.push(Tensor::from_slice(&grads[wr], w.dims(), &dev).unwrap());
        g.push(Tensor::from_slice(&grads[br], b.dims(), &dev).unwrap());
    }
    let on = (0..layers.len() - 1)
        .map(|l| {
            let h: Vec<f64> = tape
                .hidden(l)
                .iter()
                .map(|a| f64::from(u8::from(*a > 0.0)))
                .collect();
            Tensor::from_vec(h, (rows, dims[l + 1]), &dev).unwrap()
        })
        .collect();
    FusedMlpRun {
        y: Tensor::from_vec(y, (rows, out), &dev).unwrap(),
        grads: g,
        on,
    }
}

/// The fused MLP against the composition `linear -> relu -> .. -> linear` in f64, every
/// output and parameter gradient within `gamma_n` of its magnitude: forward, the magnitudes of
/// each layer's output from those of its input (a ReLU only shrinks them); backward, each
/// layer's [`linear_magnitudes`] with the upstream magnitude masked where the ReLU was off.
///
/// The reference takes each ReLU's on/off from the fused run: a pre-activation within its
/// rounding of 0 may fall on either side of the kink in f32 and in f64, and neither is wrong.
/// Where they differ the reference passes (or stops) a value that is itself within the bound
/// of 0, so the bound still holds; everywhere else this is the exact ReLU. The test checks
/// that the masks agree with the exact ReLU except at such elements.
fn check_mlp_against_reference(
    x: &Var,
    layers: &[(Var, Var)],
    tolerance: Tolerance,
) -> Result<(), TestCaseError> {
    let dev = Device::Cpu;
    let rows = x.dim(0).unwrap();
    let out = layers.last().unwrap().0.dim(0).unwrap();
    let r = var_seeded(&[rows, out], 1.0, 7).as_tensor().clone();
    let f32_layers: Vec<(Tensor, Tensor)> = layers
        .iter()
        .map(|(w, b)| (w.as_tensor().clone(), b.as_tensor().clone()))
        .collect();
    let fused = fused_mlp_run(x.as_tensor(), &f32_layers, &r);
    let (yf, gf) = (&fused.y, &fused.grads);
    let to64 = |t: &Tensor| Var::from_tensor(&t.to_dtype(DType::F64).unwrap()).unwrap();
    let vars64: Vec<(Var, Var)> = layers
        .iter()
        .map(|(w, b)| (to64(w.as_tensor()), to64(b.as_tensor())))
        .collect();
    let (x64, r64) = (
        x.as_tensor().to_dtype(DType::F64).unwrap(),
        r.to_dtype(DType::F64).unwrap(),
    );
    let gamma = tolerance.gamma();
    // Forward in f64, keeping each layer's input magnitude.
    let (mut a, mut mag) = (x64.clone(), abs(&x64));
    let mut input_mags = Vec::new();
    // The forward's own chain so far: each layer's product and bias.
    let mut forward_n = 0;
    for (l, (w, b)) in vars64.iter().enumerate() {
        let z = reference::linear(&a, w.as_tensor(), b.as_tensor()).unwrap();
        let z_mag = linear_forward_magnitude(&mag, w.as_tensor(), b.as_tensor());
        input_mags.push(mag.clone());
        forward_n += w.dim(1).unwrap() + 1;
        if l + 1 < vars64.len() {
            let on = &fused.on[l];
            // Where the fused ReLU and the exact one disagree, the pre-activation is within
            // the forward's bound of 0.
            let gamma_z = Tolerance { n: forward_n }.gamma();
            let exact_on = z.gt(0.0).unwrap().to_dtype(DType::F64).unwrap();
            let differ = (on - &exact_on).unwrap().abs().unwrap();
            let outside = (differ
                * (abs(&z) - (&z_mag * gamma_z).unwrap())
                    .unwrap()
                    .relu()
                    .unwrap())
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
            prop_assert!(
                outside == 0.0,
                "layer {l}: a ReLU off the exact one beyond rounding"
            );
            a = (z * on).unwrap();
        } else {
            a = z;
        }
        mag = z_mag;
    }
    let yp = a;
    // Each output against its own magnitude (the last layer's, from its inputs').
    let ratio = bound_ratio(yf, &yp, &mag, gamma);
    report_ratio("values", ratio);
    prop_assert!(ratio <= 1.0, "values: {ratio} times the bound");
    let grads = (&yp * &r64).unwrap().sum_all().unwrap().backward().unwrap();
    let mut d_mag = abs(&r64);
    let mut bounds = vec![Tensor::zeros(1, DType::F64, &dev).unwrap(); 2 * layers.len()];
    for (l, (w, _)) in vars64.iter().enumerate().rev() {
        let [dx, dw, db] = linear_magnitudes(&input_mags[l], w.as_tensor(), &d_mag);
        bounds[2 * l] = dw;
        bounds[2 * l + 1] = db;
        if l > 0 {
            d_mag = (dx * &fused.on[l - 1]).unwrap();
        }
    }
    for (i, (fused, bound)) in gf.iter().zip(&bounds).enumerate() {
        let (w, b) = &vars64[i / 2];
        let exact = grads
            .get(if i % 2 == 0 {
                w.as_tensor()
            } else {
                b.as_tensor()
            })
            .unwrap();
        let ratio = bound_ratio(fused, exact, bound, gamma);
        report_ratio(&format!("gradient-{i}"), ratio);
        prop_assert!(ratio <= 1.0, "gradient {i}: {ratio} times the bound");
    }
    Ok(())
}

/// The variables of an MLP check: `x [rows, dims[0]]` and each layer's weight and bias.
fn mlp_vars(rows: usize, dims: &[usize], seed: u64) -> (Var, Vec<(Var, Var)>) {
    let x = var_seeded(&[rows, dims[0]], 1.0, seed);
    let layers = dims
        .windows(2)
        .enumerate()
        .map(|(l, w)| {
            let s = seed ^ (l as u64 + 1) << 8;
            (
                var_seeded(&[w[1], w[0]], (1.0 / w[0] as f32).sqrt(), s),
                var_seeded(&[w[1]], 0.5, s ^ 1),
            )
        })
        .collect();
    (x, layers)
}

/// Each layer's product and bias forward; backward, the products over the widths above
/// (input gradients) and over the rows (weight and bias gradients).
fn mlp_tolerance(rows: usize, dims: &[usize]) -> Tolerance {
    let forward: usize = dims[..dims.len() - 1].iter().map(|d| d + 1).sum();
    let backward: usize = dims[1..].iter().sum::<usize>() + rows;
    Tolerance {
        n: forward + backward,
    }
}

/// Directional finite difference of `sum(MLP(x) * r)` along a random direction of the
/// parameters, against the backward's gradient.
fn check_mlp_finite_differences(rows: usize, dims: &[usize]) {
    let (x, layers) = mlp_vars(rows, dims, 5);
    let r = var_seeded(&[rows, *dims.last().unwrap()], 1.0, 8)
        .as_tensor()
        .clone();
    let ts: Vec<(Tensor, Tensor)> = layers
        .iter()
        .map(|(w, b)| (w.as_tensor().clone(), b.as_tensor().clone()))
        .collect();
    let grads = fused_mlp_run(x.as_tensor(), &ts, &r).grads;
    let dirs: Vec<Tensor> = grads
        .iter()
        .enumerate()
        .map(|(i, g)| var_seeded(g.dims(), 1.0, 9 + i as u64).as_tensor().clone())
        .collect();
    let dot = |a: &Tensor, b: &Tensor| {
        (a.to_dtype(DType::F64).unwrap() * b.to_dtype(DType::F64).unwrap())
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let analytic: f64 = grads.iter().zip(&dirs).map(|(g, u)| dot(g, u)).sum();
    // Small, so that few pre-activations cross the ReLU's kink between the two points (each
    // crossing is a true change of slope that no gradient sees); the f32 forward's rounding
    // over the step stays far below the tolerance.
    let h = 1e-4;
    let at = |sign: f64| {
        let shifted: Vec<(Tensor, Tensor)> = ts
            .iter()
            .enumerate()
            .map(|(l, (w, b))| {
                let step = |t: &Tensor, u: &Tensor| (t + (u * (sign * h)).unwrap()).unwrap();
                (step(w, &dirs[2 * l]), step(b, &dirs[2 * l + 1]))
            })
            .collect();
        dot(&fused_mlp_run(x.as_tensor(), &shifted, &r).y, &r)
    };
    let numeric = (at(1.0) - at(-1.0)) / (2.0 * h);
    let err = (numeric - analytic).abs() / analytic.abs().max(1.0);
    assert!(
        err < 1e-2,
        "finite differences {numeric} vs backward {analytic}"
    );
}

/// The GELU's roundings each way: the erf's rational function (Horner steps of 7 and 5
/// coefficients, one fused or two plain roundings each) and the product and sum around it;
/// in the derivative also the exponential (2 ulp) and its argument.
const GELU_ROUNDINGS: usize = 16;

/// Enough sequences that the block runs them in groups (at most 256 tokens each), whole and
/// for some of the tokens. An eighth of PROPTEST_CASES (which `proptest!` would impose on
/// any count set here): a case is 280-1,170 tokens, about 15 ms where the other block checks
/// take under 1, and what it adds to them, the split into groups, is the same code path in
/// every case; the kernels' arithmetic is checked below at the full count.
#[test]
fn block_in_groups_matches_the_composition() {
    let defaults = ProptestConfig::default();
    let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig {
        cases: defaults.cases.div_ceil(8),
        source_file: Some(file!()),
        test_name: Some(concat!(
            module_path!(),
            "::block_in_groups_matches_the_composition"
        )),
        ..defaults
    });
    let cases = (
        14usize..30,
        20usize..40,
        0usize..3,
        any::<u64>(),
        any::<u64>(),
    );
    if let Err(e) = runner.run(&cases, |(b, t, kind, mask, seed)| {
        check_block_at(b, t, &queries_of_kind(kind, mask, t), (2, 4, 12), seed)
    }) {
        panic!("{e}\n{runner}");
    }
}

proptest! {
    // Cases come from PROPTEST_CASES (scripts/test.sh sets them); the seed from
    // PROPTEST_RNG_SEED, fixed in CI so that a red run means a change broke something.
    #![proptest_config(ProptestConfig::default())]

    #[test]
    fn block_matches_the_composition(b in 1usize..3, t in 1usize..20, heads in 1usize..3, dh in 1usize..9, h in 1usize..40, seed in any::<u64>()) {
        // Below width 3 the layer norms are degenerate (see layer_norm_matches_the_composition):
        // their gradients are f32 rounding noise in any implementation.
        prop_assume!(heads * dh >= 3);
        check_against_reference(
            &block_vars(b, t, heads * dh, h, seed),
            &|v| fused_block(v, heads),
            &|v| reference_block(v, heads),
            block_tolerance(b, t, heads, dh, h),
            &|v, r| block_magnitudes(v, r, heads),
        )?;
    }

    // Some tokens only: the same values and gradients as the whole block's rows there.
    #[test]
    fn block_at_matches_the_composition(b in 1usize..3, t in 1usize..20, kind in 0usize..3, mask in any::<u64>(), heads in 1usize..3, dh in 1usize..9, h in 1usize..40, seed in any::<u64>()) {
        prop_assume!(heads * dh >= 3);
        check_block_at(b, t, &queries_of_kind(kind, mask, t), (heads, dh, h), seed)?;
    }

    #[test]
    fn attention_at_matches_the_composition(b in 1usize..4, t in 1usize..70, mask in any::<u64>(), heads in 1usize..4, dh in 1usize..17, seed in any::<u64>()) {
        let at = queries_of(mask, t);
        let qkv = var_seeded(&[b, t, 3 * heads * dh], 1.0, seed);
        check_against_reference(
            &[qkv],
            &|x| kernels::causal_attention_at(&x[0], heads, &at).unwrap(),
            &|x| tokens_at(&reference::causal_attention(&x[0], heads).unwrap(), &at),
            Tolerance { n: 2 * dh + 5 * t + 4 },
            &|v, r| vec![attention_magnitude(v[0].as_tensor(), &abs(v[0].as_tensor()), heads, &spread_to(&abs(r), &at, t))],
        )?;
    }

    #[test]
    fn attention_matches_the_composition(b in 1usize..4, t in 1usize..70, heads in 1usize..4, dh in 1usize..17, seed in any::<u64>()) {
        let qkv = var_seeded(&[b, t, 3 * heads * dh], 1.0, seed);
        // Scores (dh), the softmax's sum and the weighted values (t each), the exponential
        // (4); backward: the probabilities' gradient (dh) and the sums over tokens behind the
        // softmax's and q's, k's and v's gradients (3t).
        check_against_reference(
            &[qkv],
            &|x| kernels::causal_attention(&x[0], heads).unwrap(),
            &|x| reference::causal_attention(&x[0], heads).unwrap(),
            Tolerance { n: 2 * dh + 5 * t + 4 },
            &|v, r| vec![attention_magnitude(v[0].as_tensor(), &abs(v[0].as_tensor()), heads, &abs(r))],
        )?;
    }

    #[test]
    fn linear_matches_the_composition(lead in proptest::collection::vec(1usize..9, 1..4), k in 1usize..70, n in 1usize..70, seed in any::<u64>()) {
        let x_shape: Vec<usize> = lead.iter().copied().chain([k]).collect();
        let rows: usize = lead.iter().product();
        let (x, w, bias) = (var_seeded(&x_shape, 1.0, seed), var_seeded(&[n, k], 0.5, seed ^ 1), var_seeded(&[n], 1.0, seed ^ 2));
        // The product over k and the bias; backward, the products over n (dx) and over rows
        // (dW, db).
        check_against_reference(
            &[x, w, bias],
            &|v| kernels::linear(&v[0], &v[1], &v[2]).unwrap(),
            &|v| reference::linear(&v[0], &v[1], &v[2]).unwrap(),
            Tolerance { n: k + 1 + n + rows },
            &|v, r| linear_magnitudes(v[0].as_tensor(), v[1].as_tensor(), &abs(r)).into(),
        )?;
    }

    // d = 2 is degenerate: the normalised output is +-1 whatever x is, so the gradient with
    // respect to x is zero and both implementations return rounding noise.
    #[test]
    fn layer_norm_matches_the_composition(rows in 1usize..70, d in 3usize..130, seed in any::<u64>()) {
        let (x, w, bias) = (var_seeded(&[rows, d], 2.0, seed), var_seeded(&[d], 1.0, seed ^ 1), var_seeded(&[d], 1.0, seed ^ 2));
        // Mean and variance (d each) and the square root and division; backward, two means
        // over d (dx) or the sum over rows (dw, db).
        check_against_reference(
            &[x, w, bias],
            &|v| kernels::layer_norm(&v[0], &v[1], &v[2], 1e-5).unwrap(),
            &|v| reference::layer_norm(&v[0], &v[1], &v[2], 1e-5).unwrap(),
            Tolerance { n: 4 * d + rows + 8 },
            &|v, r| layer_norm_magnitudes(v[0].as_tensor(), v[1].as_tensor(), &abs(r), 1e-5).into(),
        )?;
    }

    #[test]
    fn softmax_matches_the_composition(rows in 1usize..50, d in 1usize..70, seed in any::<u64>()) {
        // The shift, the exponential (4), the sum (d), the reciprocal and the product;
        // backward, the sum of p dy (d), the difference and the product. (2d + 8 missed the
        // shift and the backward's two roundings: a case of d = 3 used 1.03 of it.)
        check_against_reference(
            &[var_seeded(&[rows, d], 3.0, seed)],
            &|v| kernels::softmax_last_dim(&v[0]).unwrap(),
            &|v| reference::softmax_last_dim(&v[0]).unwrap(),
            Tolerance { n: 2 * d + 10 },
            &|v, r| {
                let p = reference::softmax_last_dim(v[0].as_tensor()).unwrap();
                vec![softmax_magnitude(&p, &abs(r))]
            },
        )?;
    }

    #[test]
    fn gelu_matches_the_composition(n in 1usize..20000, seed in any::<u64>()) {
        check_against_reference(
            &[var_seeded(&[n], 3.0, seed)],
            &|v| kernels::gelu(&v[0]).unwrap(),
            &|v| reference::gelu(&v[0]).unwrap(),
            Tolerance { n: 2 * GELU_ROUNDINGS },
            &|v, r| vec![gelu_magnitude(v[0].as_tensor(), &abs(r))],
        )?;
    }

    // Row counts across the chunk size, so that the chunked backward's sum is checked.
    #[test]
    fn mlp_matches_the_composition(rows in 1usize..1200, dims in proptest::collection::vec(1usize..40, 2..5), seed in any::<u64>()) {
        let (x, layers) = mlp_vars(rows, &dims, seed);
        check_mlp_against_reference(&x, &layers, mlp_tolerance(rows, &dims))?;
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
    check_finite_differences(&block_vars(2, 7, 8, 12, 4), &|v| {
        fused_block_at(v, 2, &[1, 4, 6])
    });
    check_finite_differences(&[var(&[2, 9, 3 * 2 * 4], 1.0)], &|x| {
        kernels::causal_attention_at(&x[0], 2, &[0, 3, 5, 8]).unwrap()
    });
    check_mlp_finite_differences(600, &[7, 16, 9, 3]);
}

#[test]
fn the_block_gives_the_same_bits_on_one_thread_and_two() {
    // 40 sequences of 30 tokens: five groups of 8.
    let vars = block_vars(40, 30, 8, 12, 5);
    for queries in [(0..30).collect(), vec![3, 11, 12, 29]] {
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let r = var_seeded(&[40, queries.len(), 8], 1.0, 6)
                    .as_tensor()
                    .clone();
                let (y, grads) = forward_backward(&vars, &r, &|v| fused_block_at(v, 2, &queries));
                let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                (bits(&y), grads.iter().map(bits).collect::<Vec<_>>())
            })
        };
        assert_eq!(run(1), run(2), "queries {queries:?}");
    }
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
    // Some queries' rows are the same numbers (the same arithmetic per row).
    let all = kernels::attention_probs(&qkv, 2).unwrap();
    let some = kernels::attention_probs_at(&qkv, 2, &[0, 2, 5]).unwrap();
    assert_eq!(some.dims(), &[2, 2, 3, 6]);
    let diff = (tokens_at_dim(&all, 2, &[0, 2, 5]) - some)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(diff <= 1e-6, "{diff}");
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
    // No query, a position past the 5 tokens, one twice, out of order.
    let bad: [&[usize]; 4] = [&[], &[1, 5], &[2, 2], &[3, 1]];
    for queries in bad {
        assert!(
            kernels::causal_attention_at(&x, 2, queries).is_err(),
            "{queries:?} of 5"
        );
        assert!(
            kernels::attention_probs_at(&x, 2, queries).is_err(),
            "{queries:?} of 5"
        );
    }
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
    let fine = block_weights(&v);
    let bad: [&[usize]; 3] = [&[], &[0, 3], &[1, 0]];
    for queries in bad {
        assert!(
            kernels::transformer_block_at(&v[0], &fine, 2, 1e-5, queries).is_err(),
            "queries {queries:?} of 3 tokens"
        );
    }
    // An MLP of width 0: fc1 [0, 4], its bias [0], fc2 [4, 0].
    let (fc1_w, no_bias) = (
        Tensor::zeros((0, 4), DType::F32, &dev).unwrap(),
        Tensor::zeros(0, DType::F32, &dev).unwrap(),
    );
    let fc2_w = Tensor::zeros((4, 0), DType::F32, &dev).unwrap();
    let no_mlp = kernels::BlockWeights {
        fc1: (&fc1_w, &no_bias),
        fc2: (&fc2_w, fine.fc2.1),
        ..fine
    };
    let err = kernels::transformer_block(&v[0], &no_mlp, 2, 1e-5).expect_err("an MLP of width 0");
    assert!(err.to_string().contains("width 0"), "{err}");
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
    assert!(kernels::fused_mlp(&[3]).is_err(), "no layer");
    assert!(kernels::fused_mlp(&[3, 0, 2]).is_err(), "a width of 0");
    let net = kernels::fused_mlp(&[3, 4, 2]).unwrap();
    let mut tape = kernels::MlpTape::default();
    let mut y = vec![0f32; 4];
    assert!(
        net.forward(&[0.0; 5], &mut tape, &mut y).is_err(),
        "5 inputs of width 3"
    );
    assert!(
        net.forward(&[0.0; 9], &mut tape, &mut y).is_err(),
        "3 rows, 2 outputs"
    );
    net.forward(&[0.0; 6], &mut tape, &mut y).unwrap();
    let mut g = vec![0f32; net.n_params()];
    assert!(
        net.backward(&mut tape, &[0.0; 6], &mut g).is_err(),
        "3 rows of dy, 2 forward"
    );
    // A forward that fails leaves no forward to go back through, nor does a rewritten input.
    assert!(
        net.forward(&[0.0; 3], &mut tape, &mut y).is_err(),
        "one row, two outputs' room"
    );
    assert!(
        net.backward(&mut tape, &[0.0; 4], &mut g).is_err(),
        "after a failed forward"
    );
    net.forward(&[0.0; 6], &mut tape, &mut y).unwrap();
    tape.input_mut().push(1.0);
    assert!(
        net.backward(&mut tape, &[0.0; 4], &mut g).is_err(),
        "after the input changed"
    );
    let other = kernels::fused_mlp(&[3, 5, 2]).unwrap();
    let mut g5 = vec![0f32; other.n_params()];
    assert!(
        other.backward(&mut tape, &[0.0; 4], &mut g5).is_err(),
        "another MLP's tape"
    );
}

/// The bound is tight enough to see a fault far smaller than any bug that matters: a result
/// off by one part in 10^4 (about 800 f32 ulp) fails it, in the values and in one gradient.
#[test]
fn the_bound_catches_a_small_fault() {
    let vars = [
        var_seeded(&[4, 5, 12], 1.0, 1),
        var_seeded(&[7, 12], 0.5, 2),
        var_seeded(&[7], 1.0, 3),
    ];
    let check = |fused: &dyn Fn(&[Tensor]) -> Tensor| {
        check_against_reference(
            &vars,
            fused,
            &|v| reference::linear(&v[0], &v[1], &v[2]).unwrap(),
            Tolerance { n: 12 + 1 + 7 + 20 },
            &|v, r| linear_magnitudes(v[0].as_tensor(), v[1].as_tensor(), &abs(r)).into(),
        )
    };
    assert!(check(&|v| kernels::linear(&v[0], &v[1], &v[2]).unwrap()).is_ok());
    let off_value =
        |v: &[Tensor]| (kernels::linear(&v[0], &v[1], &v[2]).unwrap() * 1.0001).unwrap();
    assert!(check(&off_value).is_err(), "values 1e-4 off");
    // The same values, the bias gradient scaled by 1 + 1e-4.
    let off_bias = |v: &[Tensor]| {
        let nudge = (&v[2] * 1e-4).unwrap();
        let zero = (&nudge - nudge.detach()).unwrap();
        kernels::linear(&v[0], &v[1], &v[2])
            .unwrap()
            .broadcast_add(&zero)
            .unwrap()
    };
    let err = check(&off_bias).expect_err("the bias gradient 1e-4 off");
    assert!(err.to_string().contains("gradient 2"), "{err}");
}

/// A tier forced through `MADT_SIMD` (as scripts/test.sh does for each tier the CPU has) is
/// the one the kernels run: a misspelt or unsupported request would test the default twice.
#[test]
fn the_forced_tier_is_the_one_that_runs() {
    let tier = kernels::simd_tier();
    eprintln!(
        "kernels: {} tier, gemm: {} tier",
        tier.name(),
        kernels::gemm_tier().name()
    );
    if let Ok(name) = std::env::var(kernels::SIMD_TIER_VAR) {
        let asked = kernels::SimdTier::from_name(&name).expect("a tier's name");
        assert!(asked.is_supported(), "{name} is not supported by this CPU");
        assert_eq!(tier, asked);
    }
}

/// The data of a joint-tokens check (no gradient), f32.
struct TokenCase {
    obs: Tensor,
    /// `[b, k, n]` u32 (table) or `[b, k, n, a]` f32.
    actions: Tensor,
    rtg: Tensor,
    stg: Tensor,
    timesteps: Tensor,
    next_rtg: Tensor,
    next_stg: Tensor,
    agent_ids: Tensor,
    /// Timestep table rows.
    times: usize,
    use_stg: bool,
    discrete: bool,
}

impl TokenCase {
    /// The case's windows, with `actions` and `agent_ids` in place of its own.
    fn input<'a>(&'a self, actions: &'a Tensor, agent_ids: &'a Tensor) -> madt_model::DtInput<'a> {
        madt_model::DtInput {
            obs: &self.obs,
            actions,
            rtg: &self.rtg,
            stg: &self.stg,
            timesteps: &self.timesteps,
            next_rtg: &self.next_rtg,
            next_stg: &self.next_stg,
            agent_ids,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn token_case(
    (b, k, n, o, s, a): (usize, usize, usize, usize, usize, usize),
    times: usize,
    use_stg: bool,
    discrete: bool,
    seed: u64,
) -> (TokenCase, Vec<Var>) {
    let dev = Device::Cpu;
    let data = |shape: &[usize], salt: u64| var_seeded(shape, 1.0, seed ^ salt).as_tensor().clone();
    let ints = |len: usize, below: usize, salt: u64| -> Vec<u32> {
        (0..len as u64)
            .map(|i| ((i.wrapping_mul(2654435761) ^ seed ^ salt) % below as u64) as u32)
            .collect()
    };
    let actions = if discrete {
        Tensor::from_vec(ints(b * k * n, a, 3), (b, k, n), &dev).unwrap()
    } else {
        data(&[b, k, n, a], 3)
    };
    // Agent ids: each window's acting order, a rotation of 0..n.
    let agent_ids: Vec<u32> = (0..b)
        .flat_map(|w| (0..n).map(move |p| ((p + w) % n) as u32))
        .collect();
    let case = TokenCase {
        obs: data(&[b, k, n, o], 1),
        actions,
        rtg: data(&[b, k], 4),
        stg: data(&[b, k, s], 5),
        // Past the table too: those steps share its last row.
        timesteps: Tensor::from_vec(ints(b * k, times + 3, 6), (b, k), &dev).unwrap(),
        next_rtg: data(&[b], 7),
        next_stg: data(&[b, s], 8),
        agent_ids: Tensor::from_vec(agent_ids, (b, n), &dev).unwrap(),
        times,
        use_stg,
        discrete,
    };
    let d = 5;
    let mut shapes: Vec<Vec<usize>> = vec![vec![d, 1], vec![d]];
    if use_stg {
        shapes.extend([vec![d, s], vec![d]]);
    }
    shapes.extend([vec![d, o], vec![d]]);
    if discrete {
        shapes.push(vec![a, d]);
    } else {
        shapes.extend([vec![d, a], vec![d]]);
    }
    shapes.extend([vec![times, d], vec![n, d]]);
    let vars = shapes
        .iter()
        .enumerate()
        .map(|(i, shape)| var_seeded(shape, 1.0, seed ^ (100 + i as u64)))
        .collect();
    (case, vars)
}

/// `(rtg, stg, obs, action, time, agent)` among the variables.
fn token_parts(v: &[Tensor], case: &TokenCase) -> [Vec<Tensor>; 6] {
    let mut it = v.iter().cloned();
    let mut take = |n: usize| -> Vec<Tensor> { (&mut it).take(n).collect() };
    let rtg = take(2);
    let stg = if case.use_stg { take(2) } else { Vec::new() };
    let obs = take(2);
    let action = take(if case.discrete { 1 } else { 2 });
    let time = take(1);
    let agent = take(1);
    [rtg, stg, obs, action, time, agent]
}

fn fused_tokens(v: &[Tensor], case: &TokenCase) -> Tensor {
    let [rtg, stg, obs, action, time, agent] = token_parts(v, case);
    let weights = kernels::TokenWeights {
        rtg: (&rtg[0], &rtg[1]),
        stg: case.use_stg.then(|| (&stg[0], &stg[1])),
        obs: (&obs[0], &obs[1]),
        action: if case.discrete {
            kernels::ActionEmbedding::Table(&action[0])
        } else {
            kernels::ActionEmbedding::Linear(&action[0], &action[1])
        },
        time: &time[0],
        agent: &agent[0],
    };
    kernels::joint_tokens(&case.input(&case.actions, &case.agent_ids), &weights).unwrap()
}

/// The joint tokens composed of candle ops in the variables' dtype, from the data mapped
/// through `data` (the identity, or `abs` for the magnitudes).
fn reference_tokens(v: &[Tensor], case: &TokenCase, data: &dyn Fn(&Tensor) -> Tensor) -> Tensor {
    let [rtg, stg, obs, action, time, agent] = token_parts(v, case);
    let dtype = v[0].dtype();
    let f = |t: &Tensor| data(&t.to_dtype(dtype).unwrap());
    let (b, k, n, _) = case.obs.dims4().unwrap();
    let d = rtg[1].dim(0).unwrap();
    let lookup = |table: &Tensor, ids: &Tensor| {
        let flat = ids.flatten_all().unwrap();
        let mut shape = ids.dims().to_vec();
        shape.push(d);
        table
            .index_select(&flat, 0)
            .unwrap()
            .reshape(shape)
            .unwrap()
    };
    let last = (case.times - 1) as f64;
    let steps = case
        .timesteps
        .to_dtype(DType::F64)
        .unwrap()
        .clamp(0f64, last)
        .unwrap();
    let next = (case
        .timesteps
        .narrow(1, k - 1, 1)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        + 1.0)
        .unwrap()
        .clamp(0f64, last)
        .unwrap();
    let ids = |t: Tensor| t.to_dtype(DType::U32).unwrap();
    let time_e = lookup(&time[0], &ids(steps)).unsqueeze(2).unwrap(); // [b, k, 1, d]
    let next_time = lookup(&time[0], &ids(next)); // [b, 1, d]
    let agent_e = lookup(&agent[0], &case.agent_ids).unsqueeze(1).unwrap(); // [b, 1, n, d]
    let lin = |x: &Tensor, p: &[Tensor]| reference::linear(x, &p[0], &p[1]).unwrap();
    let obs_e = lin(&f(&case.obs), &obs).broadcast_add(&agent_e).unwrap();
    let act_e = if case.discrete {
        lookup(&action[0], &case.actions)
    } else {
        lin(&f(&case.actions), &action)
    }
    .broadcast_add(&agent_e)
    .unwrap();
    let mut cond = vec![
        lin(&f(&case.rtg).unsqueeze(2).unwrap(), &rtg)
            .unsqueeze(2)
            .unwrap(),
    ];
    let mut next_cond = vec![lin(&f(&case.next_rtg).reshape((b, 1, 1)).unwrap(), &rtg)];
    if case.use_stg {
        cond.push(lin(&f(&case.stg), &stg).unsqueeze(2).unwrap());
        next_cond.push(lin(&f(&case.next_stg).unsqueeze(1).unwrap(), &stg));
    }
    let c = cond.len();
    let agents = Tensor::stack(&[&obs_e, &act_e], 3)
        .unwrap()
        .reshape((b, k, 2 * n, d))
        .unwrap();
    let steps = Tensor::cat(&[&Tensor::cat(&cond, 2).unwrap(), &agents], 2)
        .unwrap()
        .broadcast_add(&time_e)
        .unwrap()
        .reshape((b, k * (c + 2 * n), d))
        .unwrap();
    let next = Tensor::cat(&next_cond, 1)
        .unwrap()
        .broadcast_add(&next_time)
        .unwrap();
    Tensor::cat(&[&steps, &next], 1).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::default())]

    #[test]
    fn joint_tokens_match_the_composition(b in 1usize..4, k in 1usize..4, n in 1usize..4, o in 1usize..7, s in 1usize..3, a in 1usize..6, times in 1usize..6, use_stg in any::<bool>(), discrete in any::<bool>(), seed in any::<u64>()) {
        let (case, vars) = token_case((b, k, n, o, s, a), times, use_stg, discrete, seed);
        // A token sums at most `max(o, s, a) + 1` products and two embeddings; a parameter's
        // gradient sums over every token that reads it.
        let tokens = k * (2 + 2 * n) + 2;
        check_against_reference(
            &vars,
            &|v| fused_tokens(v, &case),
            &|v| reference_tokens(v, &case, &|t| t.clone()),
            Tolerance { n: o.max(s).max(a) + 3 + b * tokens },
            // Linear in each parameter: the terms' magnitudes are the gradients at |data|, |r|.
            &|v, r| {
                let (_, grads) = forward_backward(v, &abs(r), &|v| reference_tokens(v, &case, &|t| abs(t)));
                grads
            },
        )?;
    }
}

#[test]
fn joint_tokens_match_finite_differences() {
    for discrete in [true, false] {
        let (case, vars) = token_case((2, 3, 2, 4, 2, 3), 4, true, discrete, 11);
        check_finite_differences(&vars, &|v| fused_tokens(v, &case));
    }
}

#[test]
fn joint_tokens_refuse_what_does_not_fit() {
    let (case, vars) = token_case((2, 3, 2, 4, 2, 3), 4, true, true, 5);
    let v: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let [rtg, stg, obs, action, time, agent] = token_parts(&v, &case);
    let weights = kernels::TokenWeights {
        rtg: (&rtg[0], &rtg[1]),
        stg: Some((&stg[0], &stg[1])),
        obs: (&obs[0], &obs[1]),
        action: kernels::ActionEmbedding::Table(&action[0]),
        time: &time[0],
        agent: &agent[0],
    };
    let inputs = |actions: &Tensor, agent_ids: &Tensor| {
        kernels::joint_tokens(&case.input(actions, agent_ids), &weights).map(|_| ())
    };
    assert!(inputs(&case.actions, &case.agent_ids).is_ok());
    let dev = Device::Cpu;
    let too_big = Tensor::full(3u32, (2, 3, 2), &dev).unwrap();
    let e = inputs(&too_big, &case.agent_ids).unwrap_err().to_string();
    assert!(e.contains("actions"), "action 3 of 3: {e}");
    let no_agent = Tensor::full(2u32, (2, 2), &dev).unwrap();
    let e = inputs(&case.actions, &no_agent).unwrap_err().to_string();
    assert!(e.contains("agent ids"), "agent 2 of 2: {e}");
    // The observation weight transposed.
    let transposed = obs[0].t().unwrap().contiguous().unwrap();
    let bad = kernels::TokenWeights {
        obs: (&transposed, &obs[1]),
        ..weights
    };
    let x = case.input(&case.actions, &case.agent_ids);
    let e = kernels::joint_tokens(&x, &bad).unwrap_err().to_string();
    assert!(e.contains("shape"), "{e}");
}
