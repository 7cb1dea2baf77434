//! Overhead each regularization term adds to one training step of a stand-in for the `cpu`
//! profile model (VGG-19 at ¼ width + AirLoop GeM head, d = 256, 96×128 input), 28 images per
//! step as VIPeR.
//!
//! `step/<term>`: forward, triplet loss, the term (its extra backward for RMAS/MAS, the teacher
//! forward for distillation terms), backward, hooks, SGD. Measured in environment 1, where every
//! term is active. `step/none` is the baseline; overhead = `step/<term>` − `step/none`.
//! `term/<term>`: the term alone, forward + backward: distillation terms on a 28×256 leaf,
//! EWC/SI's quadratic penalty over the model's parameters.
//!
//! `cargo bench -p viper-regularizers` (set `RAYON_NUM_THREADS` to pin the thread count).

use std::hint::black_box;
use std::time::Duration;

use candle_core::{Device, Tensor, Var, D};
use criterion::{criterion_group, criterion_main, Criterion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use viper_regularizers::Regularizer;
use viper_regularizers::{
    AkdConfig, EwcConfig, KdConfig, MasConfig, NamedVars, PkdConfig, Regularization,
    RegularizerConfig, RkdConfig, RmasConfig, SiConfig, StepContext,
};

const IMAGES: usize = 28;

fn methods() -> Vec<(&'static str, Vec<RegularizerConfig>)> {
    use RegularizerConfig as R;
    vec![
        ("none", vec![]),
        ("rmas", vec![R::Rmas(RmasConfig::default())]),
        ("mas", vec![R::Mas(MasConfig::default())]),
        ("pkd", vec![R::Pkd(PkdConfig::default())]),
        ("rkd", vec![R::Rkd(RkdConfig::default())]),
        ("akd", vec![R::Akd(AkdConfig::default())]),
        ("kd", vec![R::Kd(KdConfig::default())]),
        ("ewc", vec![R::Ewc(EwcConfig::default())]),
        ("si", vec![R::Si(SiConfig::default())]),
        (
            "viper(rmas+pkd)",
            vec![R::Rmas(RmasConfig::default()), R::Pkd(PkdConfig::default())],
        ),
        (
            "airloop(rmas+rkd)",
            vec![R::Rmas(RmasConfig::default()), R::Rkd(RkdConfig::default())],
        ),
    ]
}

fn cosine_rows(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let dot = (a * b)?.sum(D::Minus1)?;
    let na = a.sqr()?.sum(D::Minus1)?.sqrt()?;
    let nb = b.sqr()?.sum(D::Minus1)?.sqrt()?;
    dot / (na * nb)?.clamp(1e-8, f64::INFINITY)?
}

/// VIPeR's triplet shape: 4 anchors, 4 positives, 4×5 negatives; max(0, s_an − s_ap + 1).
fn triplet(desc: &Tensor) -> candle_core::Result<Tensor> {
    let a = desc.narrow(0, 0, 4)?;
    let p = desc.narrow(0, 4, 4)?;
    let s_ap = cosine_rows(&a, &p)?; // 4
    let n = desc.narrow(0, 8, 20)?.reshape((4, 5, desc.dim(1)?))?;
    let a5 = a.unsqueeze(1)?.broadcast_as(n.shape())?;
    let s_an = cosine_rows(&a5, &n)?; // 4×5
    let margin = (s_an.broadcast_sub(&s_ap.unsqueeze(1)?)? + 1.0)?;
    margin.relu()?.mean_all()
}

/// A stand-in for the `cpu` profile model (viper-models is not a dependency of this crate):
/// the same topology, VGG-19 conv1_1..conv5_4 (3×3, pad 1, ReLU) with widths
/// [16, 32, 64, 128, 128] and 2×2 max-pools after blocks 1–4 (reshape + max, the correct-gradient
/// form), then AirLoop GeM (p = 3, signed cube root) and Linear(128→256) → LeakyReLU(0.01) →
/// Linear(256→256). Input 96×128.
struct StandIn {
    convs: Vec<(Var, Var)>,
    blocks: [usize; 5],
    mlp: [(Var, Var); 2],
}

const WIDTHS: [usize; 5] = [16, 32, 64, 128, 128];
const DEPTHS: [usize; 5] = [2, 2, 4, 4, 4];
const HEIGHT: usize = 96;
const WIDTH: usize = 128;

fn uniform(shape: &[usize], fan_in: usize, rng: &mut ChaCha8Rng) -> Var {
    let bound = 1.0 / (fan_in as f32).sqrt();
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
    Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
}

fn maxpool2x2(x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h / 2, 2, w / 2, 2))?.max(5)?.max(3)
}

impl StandIn {
    fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut convs = Vec::new();
        let mut c_in = 3;
        for (w, depth) in WIDTHS.iter().zip(DEPTHS) {
            for _ in 0..depth {
                let fan = c_in * 9;
                convs.push((
                    uniform(&[*w, c_in, 3, 3], fan, &mut rng),
                    uniform(&[*w], fan, &mut rng),
                ));
                c_in = *w;
            }
        }
        let mlp = [
            (
                uniform(&[256, 128], 128, &mut rng),
                uniform(&[256], 128, &mut rng),
            ),
            (
                uniform(&[256, 256], 256, &mut rng),
                uniform(&[256], 256, &mut rng),
            ),
        ];
        Self {
            convs,
            blocks: DEPTHS,
            mlp,
        }
    }

    fn vars(&self) -> Vec<(String, Var)> {
        let mut out = Vec::new();
        for (i, (w, b)) in self.convs.iter().enumerate() {
            out.push((format!("features.{i}.weight"), w.clone()));
            out.push((format!("features.{i}.bias"), b.clone()));
        }
        for (i, (w, b)) in self.mlp.iter().enumerate() {
            out.push((format!("aggregator.mlp.{i}.weight"), w.clone()));
            out.push((format!("aggregator.mlp.{i}.bias"), b.clone()));
        }
        out
    }

    /// `frozen`: the teacher forward, detached from the graph.
    fn forward(&self, images: &Tensor, frozen: bool) -> Tensor {
        let p = |v: &Var| {
            if frozen {
                v.as_detached_tensor()
            } else {
                v.as_tensor().clone()
            }
        };
        let mut x = images.clone();
        let mut layer = 0;
        for (block, depth) in self.blocks.iter().enumerate() {
            for _ in 0..*depth {
                let (w, b) = &self.convs[layer];
                x = x.conv2d(&p(w), 1, 1, 1, 1).unwrap();
                x = x
                    .broadcast_add(&p(b).reshape((1, (), 1, 1)).unwrap())
                    .unwrap()
                    .relu()
                    .unwrap();
                layer += 1;
            }
            if block < 4 {
                x = maxpool2x2(&x).unwrap();
            }
        }
        let m = x.powf(3.0).unwrap().mean((2, 3)).unwrap(); // B×128 (x ≥ 0 after ReLU)
        let g = m
            .clamp(1e-12, f64::INFINITY)
            .unwrap()
            .powf(1.0 / 3.0)
            .unwrap();
        let linear = |x: &Tensor, (w, b): &(Var, Var)| {
            x.matmul(&p(w).t().unwrap())
                .unwrap()
                .broadcast_add(&p(b))
                .unwrap()
        };
        let h = linear(&g, &self.mlp[0]);
        let h = h.maximum(&(&h * 0.01).unwrap()).unwrap(); // LeakyReLU(0.01)
        linear(&h, &self.mlp[1])
    }
}

struct Bench {
    model: StandIn,
    vars: Vec<(String, Var)>,
    images: Tensor,
}

impl Bench {
    fn new() -> Self {
        let model = StandIn::new(7);
        let vars = model.vars();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = IMAGES * 3 * HEIGHT * WIDTH;
        let pixels: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..1.0)).collect();
        let images = Tensor::from_vec(pixels, (IMAGES, 3, HEIGHT, WIDTH), &Device::Cpu).unwrap();
        Self {
            model,
            vars,
            images,
        }
    }

    fn step(&self, reg: &mut Regularization) {
        let vars: &NamedVars = &self.vars;
        let teacher = reg
            .needs_teacher()
            .then(|| self.model.forward(&self.images, true));
        let desc = self.model.forward(&self.images, false);
        let ctx = StepContext {
            descriptors: &desc,
            teacher_descriptors: teacher.as_ref(),
            vars,
        };
        let mut loss = triplet(&desc).unwrap();
        if let Some(r) = reg.step_loss(&ctx).unwrap() {
            loss = (loss + r).unwrap();
        }
        let grads = loss.backward().unwrap();
        reg.after_backward(&grads, vars).unwrap();
        // Plain SGD with a tiny lr: keeps the model (and timings) stable across iterations.
        for (_, v) in vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                v.set(&(v.as_tensor().detach() - (g * 1e-6).unwrap()).unwrap())
                    .unwrap();
            }
        }
        reg.after_optimizer_step(vars).unwrap();
        black_box(loss);
    }

    /// A regularization in environment 1: one step of env 0 gave it an importance and a teacher.
    fn warmed(&self, configs: &[RegularizerConfig]) -> Regularization {
        let mut reg = Regularization::from_configs(configs).unwrap();
        reg.begin_environment(0, &self.vars).unwrap();
        self.step(&mut reg);
        reg.end_environment(&self.vars).unwrap();
        reg.begin_environment(1, &self.vars).unwrap();
        reg
    }
}

fn bench_steps(c: &mut Criterion) {
    let bench = Bench::new();
    let params: usize = bench.vars.iter().map(|(_, v)| v.elem_count()).sum();
    eprintln!(
        "cpu profile: {} trainable tensors, {params} parameters, {IMAGES} images",
        bench.vars.len()
    );
    let mut group = c.benchmark_group("step");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(20));
    for (name, configs) in methods() {
        let mut reg = bench.warmed(&configs);
        group.bench_function(name, |b| b.iter(|| bench.step(&mut reg)));
    }
    group.finish();
}

fn bench_terms(c: &mut Criterion) {
    let bench = Bench::new();
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut uniform_values =
        |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let student = Var::from_tensor(
        &Tensor::from_vec(uniform_values(IMAGES * 256), (IMAGES, 256), &dev).unwrap(),
    )
    .unwrap();
    let teacher = Tensor::from_vec(uniform_values(IMAGES * 256), (IMAGES, 256), &dev).unwrap();
    let mut group = c.benchmark_group("term");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    // Distillation terms on a 28×256 leaf; EWC/SI = the quadratic penalty over the model's
    // parameters (RMAS/MAS pay the same penalty plus their importance backward, which needs the
    // network: see `step/rmas`).
    for (name, configs) in methods() {
        if !matches!(name, "pkd" | "rkd" | "akd" | "kd" | "ewc" | "si") {
            continue;
        }
        let mut reg = bench.warmed(&configs);
        let distill = reg.needs_teacher();
        group.bench_function(name, |b| {
            b.iter(|| {
                let desc = student.as_tensor().clone();
                let ctx = StepContext {
                    descriptors: &desc,
                    teacher_descriptors: distill.then_some(&teacher),
                    vars: &bench.vars,
                };
                let loss = reg.step_loss(&ctx).unwrap().unwrap();
                black_box(loss.backward().unwrap());
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_steps, bench_terms);
criterion_main!(benches);
