//! Importance accumulation and penalties against closed forms on toy models.

use candle_core::{Device, Tensor, Var};

use super::{assert_all_close, assert_close, flat, one_var, rows, scalar, sgd};
use crate::compose::{Regularization, WeightedTerm};
use crate::ewc::{Ewc, EwcNormaliser};
use crate::mas::{ImportanceMode, OutputSensitivity};
use crate::si::{Si, SiPath};
use crate::term::{NamedVars, Regularizer, StepContext};

const D: usize = 2; // descriptor size
const M: usize = 3; // input size
const B: usize = 3; // descriptors per step
const K: usize = 3; // steps

/// Deterministic inputs x[k][i] ∈ R³ of step k.
fn inputs(k: usize) -> Vec<[f64; M]> {
    (0..B)
        .map(|i| std::array::from_fn(|j| ((1 + 7 * k + 3 * i + j) as f64).sin() + 0.1))
        .collect()
}

const W0: [[f64; M]; D] = [[0.8, -0.3, 0.5], [0.2, 0.9, -0.6]];

fn weight_var() -> Vec<(String, Var)> {
    let flat: Vec<f64> = W0.iter().flatten().copied().collect();
    one_var("w", Tensor::from_vec(flat, (D, M), &Device::Cpu).unwrap())
}

/// Descriptors y_i = W x_i, i.e. X Wᵀ (B×D), in the graph of W.
fn descriptors(vars: &NamedVars, x: &[[f64; M]]) -> Tensor {
    let xs: Vec<&[f64]> = x.iter().map(|r| r.as_slice()).collect();
    rows(&xs)
        .matmul(&vars[0].1.as_tensor().t().unwrap())
        .unwrap()
}

/// (y_k, ‖y_k‖, u_k = y_k/‖y_k‖) for the inputs of one step at W0.
fn forward(x: &[[f64; M]]) -> Vec<([f64; D], f64, [f64; D])> {
    x.iter()
        .map(|xk| {
            let y: [f64; D] = std::array::from_fn(|r| (0..M).map(|j| W0[r][j] * xk[j]).sum());
            let n = y.iter().map(|v| v * v).sum::<f64>().sqrt();
            (y, n, y.map(|v| v / n))
        })
        .collect()
}

/// Analytic ∂‖C‖_F/∂W with C_ij = u_i·u_j:
/// ∂‖C‖/∂u_k = (2/‖C‖) Σ_j C_kj u_j; ∂/∂y_k = (I − u_k u_kᵀ)(∂/∂u_k)/‖y_k‖; ∂/∂W = Σ_k (∂/∂y_k) x_kᵀ.
fn rmas_gradient(x: &[[f64; M]]) -> [[f64; M]; D] {
    let f = forward(x);
    let dot = |a: &[f64; D], b: &[f64; D]| a.iter().zip(b).map(|(p, q)| p * q).sum::<f64>();
    let c: Vec<Vec<f64>> = f
        .iter()
        .map(|a| f.iter().map(|b| dot(&a.2, &b.2)).collect())
        .collect();
    let frob = c.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
    let mut g = [[0.0; M]; D];
    for k in 0..B {
        let gu: [f64; D] =
            std::array::from_fn(|r| 2.0 / frob * (0..B).map(|j| c[k][j] * f[j].2[r]).sum::<f64>());
        let along = dot(&f[k].2, &gu);
        let gy: [f64; D] = std::array::from_fn(|r| (gu[r] - along * f[k].2[r]) / f[k].1);
        for (r, row) in g.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v += gy[r] * x[k][j];
            }
        }
    }
    g
}

/// Analytic ∂(mean_k ‖y_k‖)/∂W = Σ_k u_k x_kᵀ / B.
fn mas_gradient(x: &[[f64; M]]) -> [[f64; M]; D] {
    let f = forward(x);
    let mut g = [[0.0; M]; D];
    for k in 0..B {
        for (r, row) in g.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v += f[k].2[r] * x[k][j] / B as f64;
            }
        }
    }
    g
}

/// Runs K steps of environment 0 (W fixed) and returns Ω̄_old after it ends.
fn accumulated(mut term: OutputSensitivity) -> Vec<f64> {
    let vars = weight_var();
    term.begin_environment(0, &vars).unwrap();
    for k in 0..K {
        let y = descriptors(&vars, &inputs(k));
        let ctx = StepContext {
            descriptors: &y,
            teacher_descriptors: None,
            vars: &vars,
        };
        assert!(
            term.step_loss(&ctx).unwrap().is_none(),
            "no penalty in env 0"
        );
    }
    // Ω after K steps of B images: Σ_k imp_k / (B·K); still the current Ω before the end.
    let current = flat(&term.current_importance()["w"]);
    term.end_environment(&vars).unwrap();
    let old = flat(&term.old_importance()["w"]);
    assert_eq!(current, old, "one finished environment: Ω̄_old = its Ω");
    old
}

fn closed_form(grad: fn(&[[f64; M]]) -> [[f64; M]; D], imp: fn(f64) -> f64) -> Vec<f64> {
    let mut sum = [0.0; D * M];
    for k in 0..K {
        let g = grad(&inputs(k));
        for (s, v) in sum.iter_mut().zip(g.iter().flatten()) {
            *s += imp(*v);
        }
    }
    sum.iter().map(|s| s / (B * K) as f64).collect()
}

#[test]
fn rmas_importance_is_the_running_mean_of_abs_gradients() {
    let got = accumulated(OutputSensitivity::rmas(ImportanceMode::Abs, 1e-8));
    assert_all_close(
        &got,
        &closed_form(rmas_gradient, f64::abs),
        1e-9,
        "RMAS Ω (abs)",
    );
}

#[test]
fn rmas_squared_importance_is_the_running_mean_of_squared_gradients() {
    let got = accumulated(OutputSensitivity::rmas(ImportanceMode::Squared, 1e-8));
    assert_all_close(
        &got,
        &closed_form(rmas_gradient, |g| g * g),
        1e-9,
        "RMAS Ω (squared)",
    );
}

#[test]
fn mas_importance_is_the_running_mean_of_abs_norm_gradients() {
    let got = accumulated(OutputSensitivity::mas(ImportanceMode::Abs));
    assert_all_close(&got, &closed_form(mas_gradient, f64::abs), 1e-9, "MAS Ω");
}

/// θ (2×2) with loss Σ c ⊙ θ, so the gradient of each step is exactly c.
fn ewc_steps(ewc: &mut Ewc, vars: &NamedVars, c: &Tensor, steps: usize, batch: usize) {
    let y = Tensor::zeros((batch, 2), candle_core::DType::F64, &Device::Cpu).unwrap();
    for _ in 0..steps {
        let ctx = StepContext {
            descriptors: &y,
            teacher_descriptors: None,
            vars,
        };
        ewc.step_loss(&ctx).unwrap();
        let loss = (vars[0].1.as_tensor() * c).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        ewc.after_backward(&grads, vars).unwrap();
    }
}

#[test]
fn ewc_importance_and_mean_over_environments() {
    let vars = one_var("theta", rows(&[&[1.0, 2.0], &[-1.0, 0.5]]));
    let c0 = rows(&[&[1.0, -2.0], &[0.5, 0.0]]);
    let c1 = rows(&[&[3.0, 1.0], &[-1.0, 2.0]]);
    let mut ewc = Ewc::new(EwcNormaliser::Steps);
    ewc.begin_environment(0, &vars).unwrap();
    ewc_steps(&mut ewc, &vars, &c0, 2, 12);
    // Steps normaliser: Ω0 = mean over 2 steps of c0² = c0².
    assert_all_close(
        &flat(&ewc.current_importance()["theta"]),
        &[1.0, 4.0, 0.25, 0.0],
        1e-12,
        "Ω0",
    );
    ewc.end_environment(&vars).unwrap();
    ewc.begin_environment(1, &vars).unwrap();
    ewc_steps(&mut ewc, &vars, &c1, 3, 12);
    ewc.end_environment(&vars).unwrap();
    // Ω̄_old = (c0² + c1²)/2 = ([1,4,0.25,0] + [9,1,1,4])/2.
    let mean = [5.0, 2.5, 0.625, 2.0];
    assert_all_close(&flat(&ewc.old_importance()["theta"]), &mean, 1e-12, "Ω̄_old");

    ewc.begin_environment(2, &vars).unwrap();
    let delta = [0.5, -1.0, 2.0, 0.25];
    let moved = (vars[0].1.as_tensor() + rows(&[&delta[..2], &delta[2..]])).unwrap();
    vars[0].1.set(&moved).unwrap();
    let y = Tensor::zeros((12, 2), candle_core::DType::F64, &Device::Cpu).unwrap();
    let ctx = StepContext {
        descriptors: &y,
        teacher_descriptors: None,
        vars: &vars,
    };
    // Σ Ω̄ δ² = 5·0.25 + 2.5·1 + 0.625·4 + 2·0.0625 = 6.375.
    let penalty = scalar(&ewc.step_loss(&ctx).unwrap().unwrap());
    assert_close(penalty, 6.375, 1e-12, "penalty in env 2");
}

#[test]
fn ewc_airloop_normaliser_counts_two_thirds_of_the_batch() {
    let vars = one_var("theta", rows(&[&[1.0, 2.0]]));
    let c = rows(&[&[2.0, -1.0]]);
    let mut ewc = Ewc::new(EwcNormaliser::Airloop);
    ewc.begin_environment(0, &vars).unwrap();
    ewc_steps(&mut ewc, &vars, &c, 4, 12);
    // 4 steps counting 2·⌊12/3⌋ = 8 each: Ω = 4·c²/(8·4) = c²/8 = [0.5, 0.125].
    assert_all_close(
        &flat(&ewc.current_importance()["theta"]),
        &[0.5, 0.125],
        1e-12,
        "Ω",
    );
}

#[test]
fn penalty_is_zero_at_the_anchor_and_its_gradient_is_two_lambda_omega_delta() {
    let vars = one_var("theta", rows(&[&[1.0, 2.0], &[-1.0, 0.5]]));
    let c = rows(&[&[1.0, -2.0], &[0.5, 3.0]]);
    let lambda = 200.0;
    let mut reg = Regularization::new(vec![WeightedTerm {
        weight: lambda,
        term: Box::new(Ewc::new(EwcNormaliser::Steps)),
    }]);
    reg.begin_environment(0, &vars).unwrap();
    let y = Tensor::zeros((12, 2), candle_core::DType::F64, &Device::Cpu).unwrap();
    let ctx = StepContext {
        descriptors: &y,
        teacher_descriptors: None,
        vars: &vars,
    };
    assert!(reg.step_loss(&ctx).unwrap().is_none(), "Ω̄_old = 0 in env 0");
    let loss = (vars[0].1.as_tensor() * &c).unwrap().sum_all().unwrap();
    reg.after_backward(&loss.backward().unwrap(), &vars)
        .unwrap();
    reg.end_environment(&vars).unwrap(); // Ω = c² = [1, 4, 0.25, 9]

    reg.begin_environment(1, &vars).unwrap();
    let at_anchor = reg.step_loss(&ctx).unwrap().unwrap();
    assert_eq!(scalar(&at_anchor), 0.0, "θ = θ*");

    let delta = [0.5, -1.0, 2.0, 0.25];
    let moved = (vars[0].1.as_tensor() + rows(&[&delta[..2], &delta[2..]])).unwrap();
    vars[0].1.set(&moved).unwrap();
    let penalty = reg.step_loss(&ctx).unwrap().unwrap();
    // λ Σ Ω δ² = 200·(0.25 + 4 + 1 + 0.5625) = 1162.5
    assert_close(scalar(&penalty), 1162.5, 1e-12, "λ·penalty");
    let grads = penalty.backward().unwrap();
    let g = flat(grads.get(vars[0].1.as_tensor()).unwrap());
    let omega = [1.0, 4.0, 0.25, 9.0];
    let want: Vec<f64> = omega
        .iter()
        .zip(delta)
        .map(|(o, d)| 2.0 * lambda * o * d)
        .collect();
    assert_all_close(&g, &want, 1e-12, "∂/∂θ = 2λΩ(θ − θ*)");
}

#[test]
fn curvature_limit_clamps_the_weighted_curvature_and_only_above_the_bound() {
    let vars = one_var("theta", rows(&[&[1.0, 2.0], &[-1.0, 0.5]]));
    let c = rows(&[&[1.0, -2.0], &[0.5, 3.0]]);
    let lambda = 200.0;
    let terms = || {
        Regularization::new(vec![WeightedTerm {
            weight: lambda,
            term: Box::new(Ewc::new(EwcNormaliser::Steps)),
        }])
    };
    // λ·2Ω ≤ 1200 ⇔ Ω ≤ 3: of Ω = c² = [1, 4, 0.25, 9], 4 and 9 are clamped to 3.
    let mut reg = terms();
    reg.limit_quadratic_curvature(1200.0).unwrap();
    reg.begin_environment(0, &vars).unwrap();
    let y = Tensor::zeros((12, 2), candle_core::DType::F64, &Device::Cpu).unwrap();
    let loss = (vars[0].1.as_tensor() * &c).unwrap().sum_all().unwrap();
    reg.after_backward(&loss.backward().unwrap(), &vars)
        .unwrap();
    reg.end_environment(&vars).unwrap();
    reg.begin_environment(1, &vars).unwrap();
    assert_eq!(reg.limited_elements().unwrap(), vec![("ewc", 2, 4)]);
    let delta = [0.5, -1.0, 2.0, 0.25];
    let moved = (vars[0].1.as_tensor() + rows(&[&delta[..2], &delta[2..]])).unwrap();
    vars[0].1.set(&moved).unwrap();
    let ctx = StepContext {
        descriptors: &y,
        teacher_descriptors: None,
        vars: &vars,
    };
    let penalty = reg.step_loss(&ctx).unwrap().unwrap();
    // λ Σ min(Ω, 3) δ² = 200·(0.25 + 3 + 1 + 0.1875) = 887.5
    assert_close(scalar(&penalty), 887.5, 1e-12, "clamped penalty");
    // the saved importance keeps the unclamped values: a run without the bound resumes the same
    let state = reg.export_state().unwrap();
    let mut fresh = terms();
    fresh.import_state(state, &Device::Cpu).unwrap();
    assert_close(
        scalar(&fresh.step_loss(&ctx).unwrap().unwrap()),
        1162.5,
        1e-12,
        "unbounded",
    );
    fresh.limit_quadratic_curvature(1200.0).unwrap();
    assert_close(
        scalar(&fresh.step_loss(&ctx).unwrap().unwrap()),
        887.5,
        1e-12,
        "bounded after import",
    );
    assert!(
        fresh.limit_quadratic_curvature(0.0).is_err(),
        "a zero bound is refused"
    );
}

/// Quadratic L = Σ ½ a (θ − b)² under SGD with lr η: e_t = θ_t − b = r^t e_0 (r = 1 − ηa),
/// g_t = a e_t, Δθ_t = −η g_t.
const A: [f64; 2] = [1.0, 3.0];
const BB: [f64; 2] = [0.5, -1.0];
const THETA0: [f64; 2] = [2.0, 1.0];
const ETA: f64 = 0.1;
const XI: f64 = 0.1;
const STEPS: i32 = 5;

fn si_environment(path: SiPath) -> Vec<f64> {
    let vars = one_var("theta", Tensor::new(&THETA0, &Device::Cpu).unwrap());
    let a = Tensor::new(&A, &Device::Cpu).unwrap();
    let b = Tensor::new(&BB, &Device::Cpu).unwrap();
    let y = rows(&[&[1.0, 0.0]]);
    let mut si = Si::new(XI, path);
    si.begin_environment(0, &vars).unwrap();
    for _ in 0..STEPS {
        let ctx = StepContext {
            descriptors: &y,
            teacher_descriptors: None,
            vars: &vars,
        };
        assert!(si.step_loss(&ctx).unwrap().is_none());
        let e = (vars[0].1.as_tensor() - &b).unwrap();
        let loss = ((e.sqr().unwrap() * &a).unwrap().sum_all().unwrap() * 0.5).unwrap();
        let grads = loss.backward().unwrap();
        si.after_backward(&grads, &vars).unwrap();
        sgd(&vars, &grads, ETA);
        si.after_optimizer_step(&vars).unwrap();
    }
    si.end_environment(&vars).unwrap();
    flat(&si.old_importance()["theta"])
}

#[test]
fn si_importance_matches_the_closed_form_on_a_quadratic() {
    // Standard: ω = −Σ_t g_t Δθ_t = η a² e0² Σ_{t<K} r^{2t} = η a² e0² (1 − r^{2K})/(1 − r²);
    // Δ = θ_K − θ_0 = (r^K − 1) e0; Ω = ω/(Δ² + ξ).
    let want: Vec<f64> = (0..2)
        .map(|i| {
            let (a, e0) = (A[i], THETA0[i] - BB[i]);
            let r = 1.0 - ETA * a;
            let omega = ETA * a * a * e0 * e0 * (1.0 - r.powi(2 * STEPS)) / (1.0 - r * r);
            let delta = (r.powi(STEPS) - 1.0) * e0;
            omega / (delta * delta + XI)
        })
        .collect();
    assert_all_close(&si_environment(SiPath::Standard), &want, 1e-10, "SI Ω");
}

#[test]
fn si_airloop_lagged_path_pairs_each_gradient_with_the_previous_update() {
    // Lagged: ω = −Σ_{t≥1} g_t (θ_t − θ_{t−1}) = η a² e0² Σ_{t=1}^{K−1} r^{2t−1}
    //           = η a² e0² r (1 − r^{2(K−1)})/(1 − r²).
    let want: Vec<f64> = (0..2)
        .map(|i| {
            let (a, e0) = (A[i], THETA0[i] - BB[i]);
            let r = 1.0 - ETA * a;
            let omega = ETA * a * a * e0 * e0 * r * (1.0 - r.powi(2 * (STEPS - 1))) / (1.0 - r * r);
            let delta = (r.powi(STEPS) - 1.0) * e0;
            omega / (delta * delta + XI)
        })
        .collect();
    assert_all_close(
        &si_environment(SiPath::AirloopLagged),
        &want,
        1e-10,
        "SI Ω (lagged)",
    );
}
