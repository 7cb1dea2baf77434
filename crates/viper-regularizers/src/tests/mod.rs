//! Tests against hand-computed values and closed forms. Small sizes, f64 where a value is
//! compared with arithmetic written out here.

mod config;
mod importance;
mod losses;
mod state;

use candle_core::{DType, Device, Tensor, Var};

use crate::term::NamedVars;

pub(crate) fn rows(data: &[&[f64]]) -> Tensor {
    let d = data[0].len();
    let flat: Vec<f64> = data.iter().flat_map(|r| r.iter().copied()).collect();
    Tensor::from_vec(flat, (data.len(), d), &Device::Cpu).unwrap()
}

pub(crate) fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

pub(crate) fn flat(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

pub(crate) fn assert_close(got: f64, want: f64, rel: f64, what: &str) {
    let tol = rel * want.abs().max(1e-12);
    assert!(
        (got - want).abs() <= tol,
        "{what}: got {got}, want {want} (tolerance {tol})"
    );
}

pub(crate) fn assert_all_close(got: &[f64], want: &[f64], rel: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths differ");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = rel * w.abs().max(1e-9);
        assert!((g - w).abs() <= tol, "{what}[{i}]: got {g}, want {w}");
    }
}

/// One named variable.
pub(crate) fn one_var(name: &str, t: Tensor) -> Vec<(String, Var)> {
    vec![(name.to_string(), Var::from_tensor(&t).unwrap())]
}

/// Plain SGD `θ ← θ − lr·g` on every variable with a gradient.
pub(crate) fn sgd(vars: &NamedVars, grads: &candle_core::backprop::GradStore, lr: f64) {
    for (_, v) in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            let next = (v.as_tensor().detach() - (g * lr).unwrap()).unwrap();
            v.set(&next).unwrap();
        }
    }
}
