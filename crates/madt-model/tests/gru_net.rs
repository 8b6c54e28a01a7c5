//! The recurrent network `Dense -> ReLU -> GRU -> Dense -> ReLU -> Dense` against a plain f64
//! implementation of the same function: its outputs, and every parameter's gradient against
//! central finite differences of the f64 function. The parts' own arithmetic is checked
//! against candle's composition with derived bounds in `gru.rs` and `kernels.rs`; this checks
//! how they are wired (the ReLU's mask, the cell's input gradient, the head's input gradient,
//! episode starts) and the state carried from one call to the next.

use madt_model::kernels::{GruNet, GruNetTape, fused_gru_net};

struct Case {
    steps: usize,
    rows: usize,
    x: Vec<f32>,
    h0: Vec<f32>,
    starts: Vec<bool>,
    dy: Vec<f32>,
}

fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

fn case(net: &GruNet, steps: usize, rows: usize, seed: u64) -> Case {
    let cells = steps * rows;
    Case {
        steps,
        rows,
        x: values(cells * net.in_dim(), seed, 1.5),
        h0: values(rows * net.hidden(), seed + 1, 0.8),
        // Row r's episode restarts at step r % steps (never for some rows when r >= steps).
        starts: (0..cells)
            .map(|c| {
                let (t, r) = (c / rows, c % rows);
                r % (steps + 1) == t
            })
            .collect(),
        dy: values(cells * net.out_dim(), seed + 2, 1.0),
    }
}

fn net(in_dim: usize, hidden: usize, out: usize, seed: u64) -> GruNet {
    let mut net = fused_gru_net(in_dim, hidden, out).unwrap();
    // A gain of 1 at the output and non-zero biases: every term of the gradient matters.
    net.init(seed, 1.0);
    for (k, part) in net.parts_mut().into_iter().enumerate() {
        let noise = values(part.len(), seed + 10 + k as u64, 0.05);
        for (p, n) in part.iter_mut().zip(noise) {
            *p += n;
        }
    }
    net
}

/// `sum(dy * y)` of the network with parameters `p` (encoder, cell, head, flat), in f64.
fn reference(net: &GruNet, p: &[f64], c: &Case) -> (Vec<f64>, f64) {
    let (i, h, o) = (net.in_dim(), net.hidden(), net.out_dim());
    let (enc, rest) = p.split_at(h * i + h);
    let (gru, head) = rest.split_at(2 * 3 * h * h + 6 * h);
    let (we, be) = enc.split_at(h * i);
    let (wi, rest) = gru.split_at(3 * h * h);
    let (bi, rest) = rest.split_at(3 * h);
    let (wh, bh) = rest.split_at(3 * h * h);
    let (w1, rest) = head.split_at(h * h);
    let (b1, rest) = rest.split_at(h);
    let (w2, b2) = rest.split_at(o * h);
    let lin = |w: &[f64], b: &[f64], x: &[f64]| -> Vec<f64> {
        let width = x.len();
        (0..b.len())
            .map(|r| b[r] + (0..width).map(|k| w[r * width + k] * x[k]).sum::<f64>())
            .collect()
    };
    let relu = |v: Vec<f64>| -> Vec<f64> { v.into_iter().map(|x| x.max(0.0)).collect() };
    let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
    let mut y = vec![0f64; c.steps * c.rows * o];
    let mut objective = 0.0;
    for r in 0..c.rows {
        let mut state: Vec<f64> = c.h0[r * h..(r + 1) * h]
            .iter()
            .map(|v| f64::from(*v))
            .collect();
        for t in 0..c.steps {
            let cell = t * c.rows + r;
            if c.starts[cell] {
                state.fill(0.0);
            }
            let x: Vec<f64> = c.x[cell * i..(cell + 1) * i]
                .iter()
                .map(|v| f64::from(*v))
                .collect();
            let e = relu(lin(we, be, &x));
            let gi = lin(wi, bi, &e);
            let gh = lin(wh, bh, &state);
            state = (0..h)
                .map(|u| {
                    let rg = sig(gi[u] + gh[u]);
                    let z = sig(gi[h + u] + gh[h + u]);
                    let n = (gi[2 * h + u] + rg * gh[2 * h + u]).tanh();
                    (1.0 - z) * n + z * state[u]
                })
                .collect();
            let a = relu(lin(w1, b1, &state));
            let out = lin(w2, b2, &a);
            for (k, v) in out.iter().enumerate() {
                y[cell * o + k] = *v;
                objective += f64::from(c.dy[cell * o + k]) * v;
            }
        }
    }
    (y, objective)
}

fn flat(net: &GruNet) -> Vec<f64> {
    let (e, g, h) = net.parts();
    e.params()
        .iter()
        .chain(g.params())
        .chain(h.params())
        .map(|v| f64::from(*v))
        .collect()
}

fn run(net: &GruNet, c: &Case) -> (Vec<f32>, Vec<f32>, GruNetTape) {
    let mut tape = GruNetTape::default();
    let mut y = vec![0f32; c.steps * c.rows * net.out_dim()];
    net.forward(&c.x, &c.h0, &c.starts, &mut tape, &mut y)
        .unwrap();
    let mut grads = vec![0f32; net.n_params()];
    net.backward(&mut tape, &c.dy, &mut grads).unwrap();
    (y, grads, tape)
}

/// The outputs and every gradient component against the f64 function. Tolerances: the f32
/// computation's first-order rounding bound is `gamma_k * sum |terms|` with `k` the longest
/// chain of dependent products (about `steps * (in + 5 H)`, 140 here: `gamma_140 = 8.3e-6`)
/// and terms of the size of the largest output or gradient (the gates' derivatives are at
/// most 1); the test allows 12 times that. The f64 central differences (`h = 1e-6`) are exact
/// to about `1e-10` away from a ReLU's kink, which none of the inputs is within `1e-3` of.
#[test]
fn gru_net_matches_the_f64_function_and_its_finite_differences() {
    let net = net(3, 5, 2, 4);
    let c = case(&net, 4, 3, 11);
    let (y, grads, _) = run(&net, &c);
    let p = flat(&net);
    let (y64, _) = reference(&net, &p, &c);
    let scale = y64.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    let gamma = 140.0 * f64::from(f32::EPSILON) / 2.0;
    for (k, (a, b)) in y.iter().zip(&y64).enumerate() {
        assert!(
            (f64::from(*a) - b).abs() <= 12.0 * gamma * scale,
            "output {k}: {a} vs {b}"
        );
    }
    let h = 1e-6;
    let numeric: Vec<f64> = (0..p.len())
        .map(|k| {
            let mut q = p.clone();
            q[k] += h;
            let up = reference(&net, &q, &c).1;
            q[k] -= 2.0 * h;
            let down = reference(&net, &q, &c).1;
            (up - down) / (2.0 * h)
        })
        .collect();
    let gscale = numeric.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    for (k, (a, b)) in grads.iter().zip(&numeric).enumerate() {
        assert!(
            (f64::from(*a) - b).abs() <= 12.0 * gamma * gscale,
            "gradient {k} of {}: backward {a} vs finite differences {b}",
            p.len()
        );
    }
}

/// A sequence run in two calls, the first's last state carried into the second, gives what
/// one call over the whole sequence gives (what a rollout, one step per call, relies on).
#[test]
fn the_last_state_carries_a_sequence_into_the_next_call() {
    let net = net(4, 6, 3, 2);
    let c = case(&net, 6, 5, 3);
    let (whole, _, _) = run(&net, &c);
    let (i, o) = (net.in_dim(), net.out_dim());
    let split = 2 * c.rows;
    let mut tape = GruNetTape::default();
    let mut first = vec![0f32; split * o];
    net.forward(
        &c.x[..split * i],
        &c.h0,
        &c.starts[..split],
        &mut tape,
        &mut first,
    )
    .unwrap();
    let carried = tape.last_state().to_vec();
    assert_eq!(carried.len(), c.rows * net.hidden());
    let mut second = vec![0f32; whole.len() - split * o];
    net.forward(
        &c.x[split * i..],
        &carried,
        &c.starts[split..],
        &mut tape,
        &mut second,
    )
    .unwrap();
    for (k, (a, b)) in first.iter().chain(&second).zip(&whole).enumerate() {
        assert!(
            (a - b).abs() <= 1e-6 * b.abs().max(1.0),
            "output {k}: {a} vs {b}"
        );
    }
}

#[test]
fn gru_net_gives_the_same_bits_on_one_thread_and_two() {
    // Enough rows for several cell chunks and several encoder and head chunks.
    let net = net(7, 16, 5, 8);
    let c = case(&net, 9, 150, 5);
    let on = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                let (y, g, _) = run(&net, &c);
                (y, g)
            })
    };
    assert_eq!(on(1), on(2));
}

#[test]
fn gru_net_refuses_bad_input() {
    let net = net(3, 4, 2, 1);
    let c = case(&net, 2, 3, 1);
    let mut tape = GruNetTape::default();
    let mut y = vec![0f32; 2 * 3 * 2];
    let mut grads = vec![0f32; net.n_params()];
    // No forward to go back through.
    assert!(net.backward(&mut tape, &c.dy, &mut grads).is_err());
    // An initial state that is not rows of H, inputs or outputs of the wrong size.
    assert!(
        net.forward(&c.x, &c.h0[1..], &c.starts, &mut tape, &mut y)
            .is_err()
    );
    assert!(
        net.forward(&c.x[1..], &c.h0, &c.starts, &mut tape, &mut y)
            .is_err()
    );
    assert!(
        net.forward(&c.x, &c.h0, &c.starts, &mut tape, &mut y[1..])
            .is_err()
    );
    // A failed forward leaves nothing to go back through.
    assert!(net.backward(&mut tape, &c.dy, &mut grads).is_err());
    net.forward(&c.x, &c.h0, &c.starts, &mut tape, &mut y)
        .unwrap();
    assert!(net.backward(&mut tape, &c.dy, &mut grads[1..]).is_err());
    assert!(net.backward(&mut tape, &c.dy[1..], &mut grads).is_err());
    assert!(fused_gru_net(0, 4, 2).is_err());
}
