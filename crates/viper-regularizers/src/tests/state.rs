//! Save/load round trip: a resumed run continues bit-identically.

use candle_core::{DType, Device, Tensor, Var};

use super::sgd;
use crate::compose::Regularization;
use crate::config::{EwcConfig, PkdConfig, RegularizerConfig, RkdConfig, RmasConfig, SiConfig};
use crate::state::{load_state, save_state, COUNTERS_FILE, TENSORS_FILE};
use crate::term::{NamedVars, Regularizer, StepContext};

fn method() -> Vec<RegularizerConfig> {
    vec![
        RegularizerConfig::Rmas(RmasConfig::default()),
        RegularizerConfig::Pkd(PkdConfig::default()),
        RegularizerConfig::Rkd(RkdConfig::default()),
        RegularizerConfig::Ewc(EwcConfig::default()),
        RegularizerConfig::Si(SiConfig::default()),
    ]
}

/// Linear toy model: descriptors = X Wᵀ + bias, teacher = X W_tᵀ.
struct Toy {
    vars: Vec<(String, Var)>,
    teacher_w: Tensor,
}

impl Toy {
    fn new() -> Self {
        let w = Tensor::new(
            &[
                [0.5f32, -0.2, 0.1, 0.3],
                [0.1, 0.4, -0.3, 0.2],
                [0.2, 0.1, 0.6, -0.5],
            ],
            &Device::Cpu,
        )
        .unwrap();
        let bias = Tensor::new(&[0.05f32, -0.1, 0.2], &Device::Cpu).unwrap();
        Self {
            vars: vec![
                ("head.bias".into(), Var::from_tensor(&bias).unwrap()),
                ("head.weight".into(), Var::from_tensor(&w).unwrap()),
            ],
            teacher_w: (&w * 0.9).unwrap(),
        }
    }

    fn inputs(step: usize) -> Tensor {
        let v: Vec<f32> = (0..6 * 4)
            .map(|i| ((i * 13 + step * 7) % 17) as f32 / 8.0 - 1.0)
            .collect();
        Tensor::from_vec(v, (6, 4), &Device::Cpu).unwrap()
    }

    /// One training step; returns the regularization loss bits.
    fn step(&self, reg: &mut Regularization, step: usize) -> u32 {
        let x = Self::inputs(step);
        let vars: &NamedVars = &self.vars;
        let y = x
            .matmul(&vars[1].1.as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(vars[0].1.as_tensor())
            .unwrap();
        let teacher = reg
            .needs_teacher()
            .then(|| x.matmul(&self.teacher_w.t().unwrap()).unwrap());
        let ctx = StepContext {
            descriptors: &y,
            teacher_descriptors: teacher.as_ref(),
            vars,
        };
        let task = y.sqr().unwrap().mean_all().unwrap();
        let reg_loss = reg.step_loss(&ctx).unwrap();
        let total = match &reg_loss {
            Some(r) => (&task + r).unwrap(),
            None => task,
        };
        let grads = total.backward().unwrap();
        reg.after_backward(&grads, vars).unwrap();
        sgd(vars, &grads, 0.05);
        reg.after_optimizer_step(vars).unwrap();
        reg_loss
            .map(|r| {
                r.to_dtype(DType::F32)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    .to_bits()
            })
            .unwrap_or(0)
    }

    fn weights(&self) -> Vec<Tensor> {
        self.vars
            .iter()
            .map(|(_, v)| v.as_tensor().copy().unwrap())
            .collect()
    }

    fn set_weights(&self, w: &[Tensor]) {
        for ((_, v), t) in self.vars.iter().zip(w) {
            v.set(t).unwrap();
        }
    }
}

#[test]
fn resumed_run_continues_bit_identically() {
    let toy = Toy::new();
    let mut reg = Regularization::from_configs(&method()).unwrap();
    reg.begin_environment(0, &toy.vars).unwrap();
    for s in 0..3 {
        toy.step(&mut reg, s);
    }
    reg.end_environment(&toy.vars).unwrap();
    reg.begin_environment(1, &toy.vars).unwrap();
    for s in 3..5 {
        toy.step(&mut reg, s);
    }
    let dir = tempfile::tempdir().unwrap();
    save_state(&reg, dir.path()).unwrap();
    let saved_weights = toy.weights();
    // No stored tensor may hold an autograd graph (it would keep every step's graph alive).
    for (k, t) in &reg.export_state().unwrap().tensors {
        assert!(!t.track_op(), "state tensor {k} is part of a graph");
    }

    let continued: Vec<u32> = (5..9).map(|s| toy.step(&mut reg, s)).collect();
    assert!(
        continued.iter().all(|b| *b != 0),
        "all terms active in env 1"
    );

    let mut resumed = Regularization::from_configs(&method()).unwrap();
    load_state(&mut resumed, dir.path(), &Device::Cpu).unwrap();
    // The environment is still open after a resume: starting it again would reset θ* and Ω.
    let err = format!("{:#}", resumed.begin_environment(1, &toy.vars).unwrap_err());
    assert!(err.contains("still in progress"), "{err}");
    toy.set_weights(&saved_weights);
    let replayed: Vec<u32> = (5..9).map(|s| toy.step(&mut resumed, s)).collect();
    assert_eq!(continued, replayed, "losses after resume must be bit-equal");

    // And the environment end (SI's Ω, importances) agrees too.
    reg.end_environment(&toy.vars).unwrap();
    resumed.end_environment(&toy.vars).unwrap();
    let a = reg.export_state().unwrap();
    let b = resumed.export_state().unwrap();
    assert_eq!(
        a.tensors.keys().collect::<Vec<_>>(),
        b.tensors.keys().collect::<Vec<_>>()
    );
    for (k, t) in &a.tensors {
        let x: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = b.tensors[k].flatten_all().unwrap().to_vec1().unwrap();
        assert!(
            x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
            "tensor {k} differs after resume"
        );
    }
    assert_eq!(a.counters, b.counters);
}

#[test]
fn loading_into_a_different_method_or_a_missing_dir_is_a_clear_error() {
    let toy = Toy::new();
    let mut reg = Regularization::from_configs(&method()).unwrap();
    reg.begin_environment(0, &toy.vars).unwrap();
    toy.step(&mut reg, 0);
    let dir = tempfile::tempdir().unwrap();
    save_state(&reg, dir.path()).unwrap();
    assert!(dir.path().join(TENSORS_FILE).is_file());
    assert!(dir.path().join(COUNTERS_FILE).is_file());
    // No temporary files left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);

    let mut other =
        Regularization::from_configs(&[RegularizerConfig::Rmas(RmasConfig::default())]).unwrap();
    let err = format!(
        "{:#}",
        load_state(&mut other, dir.path(), &Device::Cpu).unwrap_err()
    );
    assert!(err.contains("terms"), "{err}");

    let missing = dir.path().join("nope");
    let err = format!(
        "{:#}",
        load_state(&mut other, &missing, &Device::Cpu).unwrap_err()
    );
    assert!(err.contains(COUNTERS_FILE) && err.contains("nope"), "{err}");

    // A corrupt counters file names the file.
    std::fs::write(dir.path().join(COUNTERS_FILE), "{ not json").unwrap();
    let err = format!(
        "{:#}",
        load_state(&mut reg, dir.path(), &Device::Cpu).unwrap_err()
    );
    assert!(err.contains(COUNTERS_FILE), "{err}");
}

#[test]
fn a_method_without_tensors_round_trips() {
    let toy = Toy::new();
    let configs = [RegularizerConfig::Rkd(RkdConfig::default())];
    let mut reg = Regularization::from_configs(&configs).unwrap();
    reg.begin_environment(0, &toy.vars).unwrap();
    reg.end_environment(&toy.vars).unwrap();
    let dir = tempfile::tempdir().unwrap();
    save_state(&reg, dir.path()).unwrap();
    let mut resumed = Regularization::from_configs(&configs).unwrap();
    assert!(!resumed.needs_teacher());
    load_state(&mut resumed, dir.path(), &Device::Cpu).unwrap();
    assert!(
        resumed.needs_teacher(),
        "the teacher flag survives a resume"
    );
}
