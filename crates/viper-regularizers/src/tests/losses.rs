//! Distillation losses against hand arithmetic, invariances and gradient flow.

use candle_core::{DType, Device, Tensor, Var};

use super::{assert_close, rows, scalar};
use crate::distill::{DistillKind, Distillation, PkdScale};
use crate::term::{Regularizer, StepContext};

const SQRT_HALF: f64 = std::f64::consts::FRAC_1_SQRT_2;

fn rkd() -> Distillation {
    Distillation::new(DistillKind::Rkd {
        eps: 1e-8,
        beta: 1.0,
    })
}

fn akd() -> Distillation {
    Distillation::new(DistillKind::Akd {
        margin: 0.0002,
        beta: 1.0,
    })
}

/// s1=(1,0), s2=(0,1), s3=(1,1).
fn student() -> Tensor {
    rows(&[&[1.0, 0.0], &[0.0, 1.0], &[1.0, 1.0]])
}

/// t1=(1,0), t2=(1,0), t3=(0,1).
fn teacher() -> Tensor {
    rows(&[&[1.0, 0.0], &[1.0, 0.0], &[0.0, 1.0]])
}

#[test]
fn rkd_matches_hand_computation() {
    // Student cosines: C12 = 0, C13 = C23 = 1/√2, diagonal 1.
    // Teacher cosines: C12 = 1, C13 = C23 = 0, diagonal 1.
    // Differences: (1,2),(2,1): −1 → |x| = 1 is not < β → 1 − 0.5 = 0.5 each;
    //              (1,3),(3,1),(2,3),(3,2): 1/√2 → 0.5·0.5 = 0.25 each; diagonal 0.
    // Mean over 9 entries: (2·0.5 + 4·0.25)/9 = 2/9.
    let got = scalar(&rkd().loss(&student(), &teacher()).unwrap());
    assert_close(got, 2.0 / 9.0, 1e-12, "RKD");
}

#[test]
fn kd_matches_hand_computation() {
    // Differences 0.5, 0, 0, 2 → 0.5·0.25 = 0.125, 0, 0, 2 − 0.5 = 1.5; mean = 1.625/4.
    let s = rows(&[&[1.0, 0.0], &[0.0, 2.0]]);
    let t = rows(&[&[0.5, 0.0], &[0.0, 0.0]]);
    let got = scalar(
        &Distillation::new(DistillKind::Kd { beta: 1.0 })
            .loss(&s, &t)
            .unwrap(),
    );
    assert_close(got, 1.625 / 4.0, 1e-12, "KD");
}

/// PKD of `student()` against `teacher()` when the Gram scale is `a`.
/// Masked Grams ×a: student rows [0,0,a], [0,0,a], [a,a,0]; teacher rows [0,a,0], [a,0,0], [0,0,0].
/// Row 1: q = [1,e^a,1]/Z, p = [1,1,e^a]/Z (same Z = 2+e^a), log q − log p = [0,a,−a]
///        → KL = a(e^a − 1)/(2 + e^a). Row 2 is the same with the entries permuted.
/// Row 3: q uniform, p = [e^a,e^a,1]/Z' (Z' = 2e^a + 1)
///        → KL = Σ ⅓(−ln 3 − ln p_j) = −ln 3 − 2a/3 + ln Z'.
/// Batch mean: (KL1 + KL2 + KL3)/3.
fn pkd_expected(a: f64) -> f64 {
    let kl12 = a * (a.exp() - 1.0) / (2.0 + a.exp());
    let kl3 = -(3f64.ln()) - 2.0 * a / 3.0 + (2.0 * a.exp() + 1.0).ln();
    (2.0 * kl12 + kl3) / 3.0
}

#[test]
fn pkd_matches_hand_computation_with_both_scales() {
    let paper = Distillation::pkd(PkdScale::Paper, 0.01);
    let got = scalar(&paper.loss(&student(), &teacher()).unwrap());
    // d = 2: a = 1/√2.
    assert_close(got, pkd_expected(SQRT_HALF), 1e-10, "PKD paper scale");

    let official = Distillation::pkd(PkdScale::Official, 0.01);
    let got = scalar(&official.loss(&student(), &teacher()).unwrap());
    // a = 0.01 / round(√2) = 0.01 / 1.
    assert_close(got, pkd_expected(0.01), 1e-8, "PKD official scale");
}

#[test]
fn pkd_is_zero_for_identical_and_positive_for_different_descriptors() {
    let pkd = Distillation::pkd(PkdScale::Paper, 0.01);
    let s = rows(&[
        &[0.3, -1.2, 0.5],
        &[2.0, 0.1, -0.4],
        &[0.0, 0.7, 1.1],
        &[-0.9, 0.2, 0.3],
    ]);
    let same = scalar(&pkd.loss(&s, &s).unwrap());
    assert!(same.abs() < 1e-12, "KL(q‖q) = {same}");
    let t = (&s * 0.5)
        .unwrap()
        .broadcast_add(&rows(&[&[0.2, 0.0, -0.3]]))
        .unwrap();
    let diff = scalar(&pkd.loss(&s, &t).unwrap());
    assert!(
        diff > 1e-4,
        "KL of different Grams should be positive, got {diff}"
    );
}

#[test]
fn akd_matches_hand_computation() {
    // Student s1=(0,0), s2=(1,0), s3=(0,1); teacher t1=(0,0), t2=(1,0), t3=(2,0) (collinear).
    // Angle entries with b ≠ c, both ≠ a (all others are 0 or 1 in both, difference 0):
    //   vertex 1: student ⟨(1,0),(0,1)⟩ = 0, teacher ⟨(1,0),(1,0)⟩ = 1 → x = −1 → 0.5 (×2)
    //   vertex 2: student ⟨(−1,0),(−1,1)/√2⟩ = 1/√2, teacher ⟨(−1,0),(1,0)⟩ = −1
    //             → x = 1 + 1/√2 → x − 0.5 = 0.5 + 1/√2 (×2)
    //   vertex 3: student ⟨(0,−1),(1,−1)/√2⟩ = 1/√2, teacher ⟨(−1,0),(−1,0)⟩ = 1
    //             → x = 1/√2 − 1 → 0.5·x² (×2)
    // ReLU(ℓ − 0.0002) keeps those 6; mean = (0.5 + 0.5 + 1/√2 + 0.5(1 − 1/√2)²)/3 − 0.0002.
    let s = rows(&[&[0.0, 0.0], &[1.0, 0.0], &[0.0, 1.0]]);
    let t = rows(&[&[0.0, 0.0], &[1.0, 0.0], &[2.0, 0.0]]);
    let want = (1.0 + SQRT_HALF + 0.5 * (1.0 - SQRT_HALF).powi(2)) / 3.0 - 0.0002;
    let got = scalar(&akd().loss(&s, &t).unwrap());
    assert_close(got, want, 1e-10, "AKD");
    // Identical inputs: no positive element, mean of all (zeros) = 0.
    assert_eq!(scalar(&akd().loss(&s, &s).unwrap()), 0.0);
}

#[test]
fn akd_is_invariant_to_scaling_and_translation() {
    let s = rows(&[
        &[0.3, -1.2, 0.5],
        &[2.0, 0.1, -0.4],
        &[0.0, 0.7, 1.1],
        &[-0.9, 0.2, 0.3],
    ]);
    let t = rows(&[
        &[0.1, -1.0, 0.9],
        &[1.5, 0.4, -0.2],
        &[0.3, 0.2, 1.0],
        &[-1.1, 0.6, 0.0],
    ]);
    let shift = rows(&[&[5.0, -3.0, 0.25]]);
    let moved = |x: &Tensor, k: f64| (x * k).unwrap().broadcast_add(&shift).unwrap();
    let base = scalar(&akd().loss(&s, &t).unwrap());
    assert!(base > 0.0);
    for (k_s, k_t) in [(3.0, 1.0), (1.0, 0.2), (7.5, 7.5)] {
        let got = scalar(&akd().loss(&moved(&s, k_s), &moved(&t, k_t)).unwrap());
        assert_close(
            got,
            base,
            1e-9,
            &format!("AKD after scaling by {k_s}/{k_t} and shifting"),
        );
    }
}

/// Student and teacher as variables: the loss must send a finite, non-zero gradient to every
/// student entry it depends on and none to the teacher (it is detached inside the term).
fn check_gradient_flow(term: &Distillation) {
    let s = Var::from_tensor(
        &Tensor::new(
            &[
                [0.3f32, -1.2, 0.5],
                [2.0, 0.1, -0.4],
                [0.0, 0.7, 1.1],
                [-0.9, 0.2, 0.3],
            ],
            &Device::Cpu,
        )
        .unwrap(),
    )
    .unwrap();
    let t = Var::from_tensor(
        &Tensor::new(
            &[
                [0.1f32, -1.0, 0.9],
                [1.5, 0.4, -0.2],
                [0.3, 0.2, 1.0],
                [-1.1, 0.6, 0.0],
            ],
            &Device::Cpu,
        )
        .unwrap(),
    )
    .unwrap();
    let loss = term.loss(s.as_tensor(), t.as_tensor()).unwrap();
    let grads = loss.backward().unwrap();
    let g = grads
        .get(s.as_tensor())
        .unwrap_or_else(|| panic!("{}: no gradient reached the student", term.name()));
    let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
    assert!(g.iter().all(|x| x.is_finite()), "{}: {g:?}", term.name());
    assert!(
        g.iter().any(|x| *x != 0.0),
        "{}: all-zero gradient",
        term.name()
    );
    assert!(
        grads.get(t.as_tensor()).is_none(),
        "{}: a gradient reached the teacher",
        term.name()
    );
}

#[test]
fn distillation_gradients_reach_the_student_only() {
    check_gradient_flow(&Distillation::pkd(PkdScale::Paper, 0.01));
    check_gradient_flow(&rkd());
    check_gradient_flow(&akd());
    check_gradient_flow(&Distillation::new(DistillKind::Kd { beta: 1.0 }));
}

#[test]
fn distillation_waits_for_a_teacher_and_then_requires_it() {
    let mut term = rkd();
    let vars = super::one_var("w", Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap());
    let s = student();
    let ctx = StepContext {
        descriptors: &s,
        teacher_descriptors: None,
        vars: &vars,
    };
    assert!(
        term.step_loss(&ctx).is_err(),
        "step before begin_environment"
    );
    term.begin_environment(0, &vars).unwrap();
    assert!(!term.needs_teacher());
    assert!(
        term.step_loss(&ctx).unwrap().is_none(),
        "no teacher in env 0"
    );
    term.end_environment(&vars).unwrap();
    term.begin_environment(1, &vars).unwrap();
    assert!(term.needs_teacher());
    let err = term.step_loss(&ctx).unwrap_err().to_string();
    assert!(err.contains("teacher"), "{err}");
    let t = teacher();
    let wrong = rows(&[&[1.0, 0.0], &[0.0, 1.0]]);
    let bad = StepContext {
        teacher_descriptors: Some(&wrong),
        ..ctx
    };
    assert!(
        term.step_loss(&bad).is_err(),
        "shape mismatch must be an error"
    );
    let good = StepContext {
        teacher_descriptors: Some(&t),
        ..ctx
    };
    let loss = term.step_loss(&good).unwrap().unwrap();
    assert_close(scalar(&loss), 2.0 / 9.0, 1e-12, "RKD via step_loss");
}
