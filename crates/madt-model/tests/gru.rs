//! The fused GRU against the plain composition of candle ops in f64 (values and every
//! gradient, each element within a bound derived from the kernel's f32 roundings), by finite
//! differences, on one thread and on two, and on bad input.
//!
//! The bound comes from running the kernel's arithmetic once more in [`Bounded`] numbers: an
//! f64 value with a first-order bound on the error the same operation accumulates in f32.
//! Every operation adds its rounding (`u |result|`), every dot product the Higham bound
//! `gamma_n sum |terms|` for any summation order, and a function's input error enters times
//! its derivative's bound (1/4 for the logistic, 1 for tanh) plus its own few ulps. The fused
//! result must lie within twice that bound of the f64 reference (twice: first order only).

use candle_core::{DType, Device, Tensor, Var};
use madt_model::kernels::{FusedGru, GRU_CHUNK_ROWS, GruTape, fused_gru};
use proptest::prelude::*;

/// f32's unit roundoff.
const U: f64 = f32::EPSILON as f64 / 2.0;

fn gamma(n: usize) -> f64 {
    let nu = n as f64 * U;
    nu / (1.0 - nu)
}

/// A value and a first-order bound on the error its f32 computation carries.
#[derive(Debug, Clone, Copy)]
struct Bounded {
    v: f64,
    e: f64,
}

fn exact(v: f32) -> Bounded {
    Bounded {
        v: f64::from(v),
        e: 0.0,
    }
}

impl Bounded {
    fn add(self, o: Bounded) -> Bounded {
        let v = self.v + o.v;
        Bounded {
            v,
            e: self.e + o.e + U * v.abs(),
        }
    }
    fn sub(self, o: Bounded) -> Bounded {
        let v = self.v - o.v;
        Bounded {
            v,
            e: self.e + o.e + U * v.abs(),
        }
    }
    fn mul(self, o: Bounded) -> Bounded {
        let v = self.v * o.v;
        Bounded {
            v,
            e: self.v.abs() * o.e + o.v.abs() * self.e + self.e * o.e + U * v.abs(),
        }
    }
    /// `1 / (1 + exp(-x))`: the kernel's own (6 unit roundoffs: its exponential's 4, the sum
    /// and the division), and the input's error times the derivative's bound 1/4.
    fn sigmoid(self) -> Bounded {
        let v = 1.0 / (1.0 + (-self.v).exp());
        Bounded {
            v,
            e: 0.25 * self.e + 6.0 * U * v,
        }
    }
    /// `tanh`: the kernel's own (6 unit roundoffs), the input's error times the derivative's
    /// bound 1.
    fn tanh(self) -> Bounded {
        let v = self.v.tanh();
        Bounded {
            v,
            e: self.e + 6.0 * U * v.abs(),
        }
    }
}

/// `init + sum_j a_j b_j`, any summation order: `gamma_n` over the terms' magnitudes.
fn dot(init: Bounded, terms: impl Iterator<Item = (Bounded, Bounded)>) -> Bounded {
    let (mut v, mut e, mut mag, mut n) = (init.v, init.e, init.v.abs(), 1usize);
    for (a, b) in terms {
        v += a.v * b.v;
        e += a.v.abs() * b.e + b.v.abs() * a.e + a.e * b.e;
        mag += (a.v * b.v).abs();
        n += 1;
    }
    Bounded {
        v,
        e: e + gamma(n) * mag,
    }
}

/// One check: sizes, inputs, parameters and the upstream gradient `r` of `sum(h * r)`.
struct Case {
    steps: usize,
    rows: usize,
    i: usize,
    h: usize,
    x: Vec<f32>,
    h0: Vec<f32>,
    starts: Vec<bool>,
    params: Vec<f32>,
    r: Vec<f32>,
}

fn normals(n: usize, sd: f32, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut uniform = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let (a, b) = (uniform(), uniform());
            ((-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()) as f32 * sd
        })
        .collect()
}

fn case(steps: usize, rows: usize, i: usize, h: usize, seed: u64) -> (Case, FusedGru) {
    let mut gru = fused_gru(i, h).unwrap();
    let n = gru.n_params();
    // Weights of scale 1 / sqrt(fan in) and biases of 0.5, so that the gates are not saturated.
    let params: Vec<f32> = normals(n, 0.6 / (i.max(h) as f32).sqrt(), seed ^ 1)
        .into_iter()
        .zip(normals(n, 0.5, seed ^ 2))
        .enumerate()
        .map(|(k, (w, b))| {
            let g = 3 * h;
            let bias = (g * i..g * i + g).contains(&k) || k >= g * (i + 1) + g * h;
            if bias { b } else { w }
        })
        .collect();
    gru.params_mut().copy_from_slice(&params);
    let starts = normals(steps * rows, 1.0, seed ^ 3)
        .iter()
        .map(|v| *v > 1.0)
        .collect();
    let c = Case {
        steps,
        rows,
        i,
        h,
        x: normals(steps * rows * i, 1.0, seed ^ 4),
        h0: normals(rows * h, 0.5, seed ^ 5),
        starts,
        params,
        r: normals(steps * rows * h, 1.0, seed ^ 6),
    };
    (c, gru)
}

/// What a GRU computes: outputs and the gradients of `sum(h * r)`.
struct Run {
    h: Vec<f64>,
    grads: Vec<f64>,
    dx: Vec<f64>,
    dh0: Vec<f64>,
}

fn fused_run(gru: &FusedGru, c: &Case) -> Run {
    let mut tape = GruTape::default();
    let mut h = vec![0f32; c.steps * c.rows * c.h];
    gru.forward(&c.x, &c.h0, &c.starts, &mut tape, &mut h)
        .unwrap();
    let mut grads = vec![0f32; gru.n_params()];
    let (mut dx, mut dh0) = (vec![0f32; c.x.len()], vec![0f32; c.h0.len()]);
    gru.backward(&tape, &c.r, &mut grads, &mut dx, &mut dh0)
        .unwrap();
    let wide = |v: Vec<f32>| v.into_iter().map(f64::from).collect();
    Run {
        h: wide(h),
        grads: wide(grads),
        dx: wide(dx),
        dh0: wide(dh0),
    }
}

/// The GRU as a composition of differentiable candle ops in f64, its gradients by autograd.
fn reference_run(c: &Case) -> Run {
    let dev = Device::Cpu;
    let (g, i, h) = (3 * c.h, c.i, c.h);
    let t64 = |v: &[f32], shape: &[usize]| {
        Var::from_tensor(
            &Tensor::from_vec(v.to_vec(), shape, &dev)
                .unwrap()
                .to_dtype(DType::F64)
                .unwrap(),
        )
        .unwrap()
    };
    let p = &c.params;
    let w_i = t64(&p[..g * i], &[g, i]);
    let b_i = t64(&p[g * i..g * i + g], &[g]);
    let w_h = t64(&p[g * i + g..g * i + g + g * h], &[g, h]);
    let b_h = t64(&p[g * i + g + g * h..], &[g]);
    let x = t64(&c.x, &[c.steps, c.rows, i]);
    let h0 = t64(&c.h0, &[c.rows, h]);
    let sig = |a: &Tensor| {
        a.neg()
            .unwrap()
            .exp()
            .unwrap()
            .affine(1.0, 1.0)
            .unwrap()
            .recip()
            .unwrap()
    };
    let mut state = h0.as_tensor().clone();
    let mut outs = Vec::new();
    for t in 0..c.steps {
        let keep: Vec<f64> = (0..c.rows)
            .map(|b| if c.starts[t * c.rows + b] { 0.0 } else { 1.0 })
            .collect();
        let keep = Tensor::from_vec(keep, (c.rows, 1), &dev).unwrap();
        let hp = state.broadcast_mul(&keep).unwrap();
        let xt = x.as_tensor().get(t).unwrap();
        let xi = xt
            .matmul(&w_i.as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(b_i.as_tensor())
            .unwrap();
        let hh = hp
            .matmul(&w_h.as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(b_h.as_tensor())
            .unwrap();
        let part = |m: &Tensor, k: usize| m.narrow(1, k * h, h).unwrap();
        let r = sig(&(part(&xi, 0) + part(&hh, 0)).unwrap());
        let z = sig(&(part(&xi, 1) + part(&hh, 1)).unwrap());
        let n = (part(&xi, 2) + (&r * part(&hh, 2)).unwrap())
            .unwrap()
            .tanh()
            .unwrap();
        state = ((z.affine(-1.0, 1.0).unwrap() * n).unwrap() + (&z * hp).unwrap()).unwrap();
        outs.push(state.clone());
    }
    let out = Tensor::stack(&outs, 0).unwrap();
    let r = Tensor::from_vec(c.r.clone(), (c.steps, c.rows, h), &dev)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap();
    let grads = (&out * r).unwrap().sum_all().unwrap().backward().unwrap();
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let grad = |v: &Var| flat(grads.get(v.as_tensor()).unwrap());
    Run {
        h: flat(&out),
        grads: [grad(&w_i), grad(&b_i), grad(&w_h), grad(&b_h)].concat(),
        dx: grad(&x),
        dh0: grad(&h0),
    }
}

/// The kernel's arithmetic in [`Bounded`] numbers: error bounds for every output, parameter
/// gradient, input gradient and initial-state gradient (the same order as [`Run`]).
// The indices mirror the kernel's loops over gates, units and steps.
#[allow(clippy::needless_range_loop)]
fn bounds(c: &Case) -> Run {
    let (g, i, hd, m, steps) = (3 * c.h, c.i, c.h, c.rows, c.steps);
    let p: Vec<Bounded> = c.params.iter().map(|v| exact(*v)).collect();
    let (w_i, rest) = p.split_at(g * i);
    let (b_i, rest) = rest.split_at(g);
    let (w_h, b_h) = rest.split_at(g * hd);
    let x: Vec<Bounded> = c.x.iter().map(|v| exact(*v)).collect();
    let zero = exact(0.0);
    let one = exact(1.0);
    // Forward, keeping what the backward reads.
    let (mut hp_all, mut gates, mut hn_all, mut out) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut state: Vec<Bounded> = c.h0.iter().map(|v| exact(*v)).collect();
    for t in 0..steps {
        let mut next = vec![zero; m * hd];
        for b in 0..m {
            let hp: Vec<Bounded> = if c.starts[t * m + b] {
                vec![zero; hd]
            } else {
                state[b * hd..(b + 1) * hd].to_vec()
            };
            let xb = &x[(t * m + b) * i..(t * m + b + 1) * i];
            let xi: Vec<Bounded> = (0..g)
                .map(|k| dot(b_i[k], (0..i).map(|j| (w_i[k * i + j], xb[j]))))
                .collect();
            let hh: Vec<Bounded> = (0..g)
                .map(|k| dot(b_h[k], (0..hd).map(|j| (w_h[k * hd + j], hp[j]))))
                .collect();
            let mut gate = vec![zero; g];
            for k in 0..hd {
                let r = xi[k].add(hh[k]).sigmoid();
                let z = xi[hd + k].add(hh[hd + k]).sigmoid();
                let n = xi[2 * hd + k].add(r.mul(hh[2 * hd + k])).tanh();
                gate[k] = r;
                gate[hd + k] = z;
                gate[2 * hd + k] = n;
                next[b * hd + k] = one.sub(z).mul(n).add(z.mul(hp[k]));
            }
            hn_all.push(hh[2 * hd..].to_vec());
            gates.push(gate);
            hp_all.push(hp);
        }
        out.extend_from_slice(&next);
        state = next;
    }
    // Backward through time.
    let up: Vec<Bounded> = c.r.iter().map(|v| exact(*v)).collect();
    let mut carry = vec![zero; m * hd];
    let (mut dxi_all, mut dhh_all) = (vec![Vec::new(); steps * m], vec![Vec::new(); steps * m]);
    let mut dh0 = vec![zero; m * hd];
    for t in (0..steps).rev() {
        let mut next_carry = vec![zero; m * hd];
        for b in 0..m {
            let s = t * m + b;
            let (gate, hp, hn) = (&gates[s], &hp_all[s], &hn_all[s]);
            let (mut dxi, mut dhh, mut dhp) = (vec![zero; g], vec![zero; g], vec![zero; hd]);
            for k in 0..hd {
                let (r, z, n) = (gate[k], gate[hd + k], gate[2 * hd + k]);
                let d = up[s * hd + k].add(carry[b * hd + k]);
                let dz = d.mul(hp[k].sub(n)).mul(z).mul(one.sub(z));
                let dn = d.mul(one.sub(z)).mul(one.sub(n.mul(n)));
                let dr = dn.mul(hn[k]).mul(r).mul(one.sub(r));
                dxi[k] = dr;
                dxi[hd + k] = dz;
                dxi[2 * hd + k] = dn;
                dhh[k] = dr;
                dhh[hd + k] = dz;
                dhh[2 * hd + k] = dn.mul(r);
                dhp[k] = d.mul(z);
            }
            for k in 0..hd {
                let total = dot(dhp[k], (0..g).map(|q| (dhh[q], w_h[q * hd + k])));
                if c.starts[s] {
                    // No gradient flows to before a reset.
                } else if t == 0 {
                    dh0[b * hd + k] = total;
                } else {
                    next_carry[b * hd + k] = total;
                }
            }
            dxi_all[s] = dxi;
            dhh_all[s] = dhh;
        }
        carry = next_carry;
    }
    // Parameter gradients: sums over every step and row (per chunk, then over the chunks).
    let n_sum = steps * m + m.div_ceil(GRU_CHUNK_ROWS);
    let sum = |terms: &mut dyn Iterator<Item = (Bounded, Bounded)>| {
        let (mut v, mut e, mut mag) = (0.0, 0.0, 0.0);
        for (a, b) in terms {
            v += a.v * b.v;
            e += a.v.abs() * b.e + b.v.abs() * a.e + a.e * b.e;
            mag += (a.v * b.v).abs();
        }
        Bounded {
            v,
            e: e + gamma(n_sum + 1) * mag,
        }
    };
    let mut grads = Vec::new();
    for q in 0..g {
        for j in 0..i {
            grads.push(sum(
                &mut (0..steps * m).map(|s| (dxi_all[s][q], x[s * i + j]))
            ));
        }
    }
    for q in 0..g {
        grads.push(sum(&mut (0..steps * m).map(|s| (dxi_all[s][q], one))));
    }
    for q in 0..g {
        for k in 0..hd {
            grads.push(sum(
                &mut (0..steps * m).map(|s| (dhh_all[s][q], hp_all[s][k]))
            ));
        }
    }
    for q in 0..g {
        grads.push(sum(&mut (0..steps * m).map(|s| (dhh_all[s][q], one))));
    }
    let mut dx = Vec::new();
    for s in 0..steps * m {
        for j in 0..i {
            dx.push(dot(zero, (0..g).map(|q| (dxi_all[s][q], w_i[q * i + j]))));
        }
    }
    let errors = |v: Vec<Bounded>| v.into_iter().map(|b| b.e).collect();
    Run {
        h: errors(out),
        grads: errors(grads),
        dx: errors(dx),
        dh0: errors(dh0),
    }
}

/// The largest `|fused - reference| / (2 bound)` over `what`'s elements.
fn worst(
    what: &str,
    fused: &[f64],
    reference: &[f64],
    bound: &[f64],
) -> Result<f64, TestCaseError> {
    prop_assert_eq!(fused.len(), reference.len(), "{}: lengths", what);
    let mut worst = 0f64;
    for (k, ((f, r), b)) in fused.iter().zip(reference).zip(bound).enumerate() {
        let ratio = (f - r).abs() / (2.0 * b).max(f64::MIN_POSITIVE);
        prop_assert!(
            ratio <= 1.0,
            "{} [{}]: fused {} vs f64 {}, bound {}",
            what,
            k,
            f,
            r,
            b
        );
        worst = worst.max(ratio);
    }
    Ok(worst)
}

proptest! {
    #![proptest_config(ProptestConfig::default())]

    // Row counts across the chunk size, so that the chunked sums are checked; resets about
    // one step in six.
    #[test]
    fn gru_matches_the_composition(steps in 1usize..7, rows in 1usize..140, i in 1usize..6, h in 1usize..9, seed in any::<u64>()) {
        let (c, gru) = case(steps, rows, i, h, seed);
        let fused = fused_run(&gru, &c);
        let reference = reference_run(&c);
        let b = bounds(&c);
        worst("h", &fused.h, &reference.h, &b.h)?;
        worst("parameter gradients", &fused.grads, &reference.grads, &b.grads)?;
        worst("input gradients", &fused.dx, &reference.dx, &b.dx)?;
        worst("initial-state gradients", &fused.dh0, &reference.dh0, &b.dh0)?;
    }
}

#[test]
fn gru_matches_finite_differences() {
    let (c, gru) = case(5, 70, 3, 4, 11);
    let analytic = fused_run(&gru, &c).grads;
    let direction = normals(gru.n_params(), 1.0, 12);
    let along: f64 = analytic
        .iter()
        .zip(&direction)
        .map(|(g, d)| g * f64::from(*d))
        .sum();
    let h = 1e-3f32;
    let at = |sign: f32| {
        let mut shifted = gru.clone();
        for (p, d) in shifted.params_mut().iter_mut().zip(&direction) {
            *p += sign * h * d;
        }
        let out = fused_run(&shifted, &c).h;
        out.iter()
            .zip(&c.r)
            .map(|(y, r)| y * f64::from(*r))
            .sum::<f64>()
    };
    let numeric = (at(1.0) - at(-1.0)) / (2.0 * f64::from(h));
    // Central differences: truncation O(h^2) and the f32 forward's rounding over 2h.
    let err = (numeric - along).abs() / along.abs().max(1.0);
    assert!(
        err < 1e-2,
        "finite differences {numeric} vs backward {along}"
    );
}

#[test]
fn gru_gives_the_same_bits_on_one_thread_and_two() {
    let (c, gru) = case(6, 3 * GRU_CHUNK_ROWS + 5, 4, 7, 21);
    let on = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| fused_run(&gru, &c))
    };
    let (one, two) = (on(1), on(2));
    assert_eq!(one.h, two.h);
    assert_eq!(one.grads, two.grads);
    assert_eq!(one.dx, two.dx);
    assert_eq!(one.dh0, two.dh0);
}

#[test]
fn gru_refuses_bad_input() {
    assert!(fused_gru(0, 4).is_err() && fused_gru(3, 0).is_err());
    let gru = fused_gru(3, 2).unwrap();
    let mut tape = GruTape::default();
    let mut h = vec![0f32; 4];
    // x for two steps of one row is 6 values; 5 is an error, as is a state of 3 values.
    assert!(
        gru.forward(&[0.0; 5], &[0.0; 2], &[true, false], &mut tape, &mut h)
            .is_err()
    );
    assert!(
        gru.forward(&[0.0; 6], &[0.0; 3], &[true, false], &mut tape, &mut h)
            .is_err()
    );
    let mut grads = vec![0f32; gru.n_params()];
    let (mut dx, mut dh0) = (vec![0f32; 6], vec![0f32; 2]);
    // A tape no forward filled.
    assert!(
        gru.backward(&tape, &[0.0; 4], &mut grads, &mut dx, &mut dh0)
            .is_err()
    );
    gru.forward(&[0.0; 6], &[0.0; 2], &[true, false], &mut tape, &mut h)
        .unwrap();
    assert!(
        gru.backward(&tape, &[0.0; 3], &mut grads, &mut dx, &mut dh0)
            .is_err()
    );
    let other = fused_gru(2, 2).unwrap();
    assert!(
        other
            .backward(&tape, &[0.0; 4], &mut grads, &mut dx, &mut dh0)
            .is_err()
    );
}
