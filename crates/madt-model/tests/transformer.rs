//! The transformer: every parameter learns, and fused and plain kernels agree.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use madt_model::{Kernels, transformer};

fn net(varmap: &VarMap) -> madt_model::Transformer {
    let vb = VarBuilder::from_varmap(varmap, DType::F32, &Device::Cpu);
    transformer(16, 2, 2, 4, vb.pp("t")).unwrap()
}

fn max_difference(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn every_parameter_receives_a_finite_nonzero_gradient() {
    for k in [Kernels::Fused, Kernels::Plain] {
        let varmap = VarMap::new();
        let t = net(&varmap);
        let x = Tensor::randn(0f32, 1.0, (3, 9, 16), &Device::Cpu).unwrap();
        let (y, _) = t.forward(&x, k, false).unwrap();
        let r = Tensor::randn(0f32, 1.0, y.shape(), &Device::Cpu).unwrap();
        let grads = (y * r).unwrap().sum_all().unwrap().backward().unwrap();
        let data = varmap.data().lock().unwrap();
        assert_eq!(
            data.len(),
            2 * 12 + 2,
            "12 tensors per block and the final norm"
        );
        for (name, var) in data.iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{k:?}: `{name}` got no gradient"));
            let g = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert!(
                g.iter().all(|x| x.is_finite()),
                "{k:?}: `{name}` has a non-finite gradient"
            );
            assert!(
                g.iter().any(|x| *x != 0.0),
                "{k:?}: `{name}` has an all-zero gradient"
            );
        }
    }
}

#[test]
fn fused_and_plain_agree() {
    let varmap = VarMap::new();
    let t = net(&varmap);
    let x = Tensor::randn(0f32, 1.0, (2, 7, 16), &Device::Cpu).unwrap();
    let (a, pa) = t.forward(&x, Kernels::Fused, true).unwrap();
    let (b, _) = t.forward(&x, Kernels::Plain, false).unwrap();
    let diff = max_difference(&a, &b);
    assert!(diff < 1e-4, "max difference {diff}");
    assert_eq!(pa.unwrap().dims(), &[2, 2, 7, 7]);
}

#[test]
fn the_fused_attention_probabilities_are_the_plain_ones() {
    let varmap = VarMap::new();
    let t = net(&varmap);
    // 7 tokens: the fused op keeps its probabilities; 130: it does not, and they are
    // recomputed.
    for tokens in [7, 130] {
        let x = Tensor::randn(0f32, 1.0, (3, tokens, 16), &Device::Cpu).unwrap();
        // Every token, the last three, and three apart from one another.
        let sets = [
            (0..tokens).collect(),
            (tokens - 3..tokens).collect(),
            vec![1, 4, tokens - 1],
        ];
        for at in sets {
            let (_, fused) = t.forward_at(&x, Kernels::Fused, true, &at).unwrap();
            let (_, plain) = t.forward_at(&x, Kernels::Plain, true, &at).unwrap();
            let (fused, plain) = (fused.unwrap(), plain.unwrap());
            assert_eq!(fused.dims(), &[3, 2, at.len(), tokens]);
            let diff = max_difference(&fused, &plain);
            assert!(diff < 1e-5, "{tokens} tokens, queries {at:?}: {diff}");
        }
    }
}

#[test]
fn bad_query_positions_are_errors_on_both_paths() {
    let varmap = VarMap::new();
    let t = net(&varmap);
    let x = Tensor::randn(0f32, 1.0, (2, 5, 16), &Device::Cpu).unwrap();
    // No query, a position past the 5 tokens, one twice, out of order.
    let bad: [&[usize]; 4] = [&[], &[1, 5], &[2, 2], &[3, 1]];
    for k in [Kernels::Fused, Kernels::Plain] {
        for at in bad {
            let err = t.forward_at(&x, k, false, at).expect_err("refused");
            assert!(
                err.to_string().contains("increasing"),
                "{k:?} {at:?}: {err}"
            );
        }
    }
    // Without blocks the final layer norm reads the rows alone: the same check.
    let empty = VarMap::new();
    let vb = VarBuilder::from_varmap(&empty, DType::F32, &Device::Cpu);
    let none = transformer(16, 0, 2, 4, vb).unwrap();
    assert!(none.forward_at(&x, Kernels::Fused, false, &[4, 4]).is_err());
    let (y, _) = none.forward_at(&x, Kernels::Fused, false, &[0, 4]).unwrap();
    assert_eq!(y.dims(), &[2, 2, 16]);
}
