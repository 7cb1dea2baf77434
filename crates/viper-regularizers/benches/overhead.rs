//! Overhead each regularization term adds to one training step of a stand-in for the `cpu`
//! profile model (VGG-19 at ¼ width + AirLoop GeM head, d = 256, 96×128 input), 28 images per
//! step as VIPeR.
//!
//! On a shared CPU the difference of two whole-step timings is lost in the noise, so each term's
//! added work is timed on its own, in environment 1 where every term is active:
//!
//! * `cpu/none`: the baseline step (forward, triplet loss, backward, SGD);
//!   `cpu/teacher_forward`: the frozen model's forward that every distillation term needs.
//! * `cpu/rmas`, `cpu/mas`: the importance backward through the network plus the penalty
//!   forward and backward (the student forward is shared, untimed).
//! * `wall/{pkd,rkd,akd,kd}`: the loss and its backward on the 28×256 descriptors (the
//!   network backward is shared); a distillation method also pays `cpu/teacher_forward`.
//! * `wall/{ewc,si}`: the penalty forward and backward plus the post-backward and post-step
//!   hooks.
//!
//! The `cpu/*` figures are process CPU time (all threads), not wall time: on a shared machine
//! they are the steady measure; divide by the thread count for an idle machine's wall time.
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
        "stand-in cpu profile: {} trainable tensors, {params} parameters, {IMAGES} images of {HEIGHT}×{WIDTH}",
        bench.vars.len()
    );
    let mut group = c.benchmark_group("cpu");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(20));
    let mut none = bench.warmed(&[]);
    group.bench_function("none", |b| {
        b.iter_custom(|iters| {
            let mut cpu = Duration::ZERO;
            for _ in 0..iters {
                let t0 = process_cpu_time();
                bench.step(&mut none);
                cpu += process_cpu_time() - t0;
            }
            cpu
        })
    });
    // The frozen teacher's forward pass, which the trainer runs for every distillation term.
    group.bench_function("teacher_forward", |b| {
        b.iter_custom(|iters| {
            let mut cpu = Duration::ZERO;
            for _ in 0..iters {
                let t0 = process_cpu_time();
                black_box(bench.model.forward(&bench.images, true));
                cpu += process_cpu_time() - t0;
            }
            cpu
        })
    });
    for (name, configs) in methods() {
        if !matches!(name, "rmas" | "mas") {
            continue;
        }
        let mut reg = bench.warmed(&configs);
        // Importance backward through the network + penalty forward and backward; the student
        // forward that it differentiates is shared with the task loss (untimed).
        group.bench_function(name, |b| {
            b.iter_custom(|iters| {
                let mut timed = Duration::ZERO;
                for _ in 0..iters {
                    let desc = bench.model.forward(&bench.images, false);
                    let ctx = StepContext {
                        descriptors: &desc,
                        teacher_descriptors: None,
                        vars: &bench.vars,
                    };
                    let t0 = process_cpu_time();
                    let loss = reg.step_loss(&ctx).unwrap().unwrap();
                    black_box(loss.backward().unwrap());
                    timed += process_cpu_time() - t0;
                }
                timed
            })
        });
    }
    group.finish();
}

/// Only the work a term adds to a step is timed; the shared forward/backward is not.
fn bench_overhead(c: &mut Criterion) {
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
    // Gradients of the right shapes for the post-backward hooks, without a network backward.
    let grads = {
        let mut total = Tensor::zeros((), candle_core::DType::F32, &dev).unwrap();
        for (_, v) in &bench.vars {
            total = (total + (v.as_tensor() * 1e-3).unwrap().sum_all().unwrap()).unwrap();
        }
        total.backward().unwrap()
    };
    let mut group = c.benchmark_group("wall");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(5));
    for (name, configs) in methods() {
        let mut reg = bench.warmed(&configs);
        match name {
            // The loss and its backward on the descriptors (the network backward is shared);
            // add `step/teacher_forward` for the whole cost.
            "pkd" | "rkd" | "akd" | "kd" => group.bench_function(name, |b| {
                b.iter(|| {
                    let desc = student.as_tensor().clone();
                    let ctx = StepContext {
                        descriptors: &desc,
                        teacher_descriptors: Some(&teacher),
                        vars: &bench.vars,
                    };
                    let loss = reg.step_loss(&ctx).unwrap().unwrap();
                    black_box(loss.backward().unwrap());
                })
            }),
            // Penalty forward + backward over the parameters, then the post-backward and
            // post-step hooks (EWC: g², SI: path integral).
            "ewc" | "si" => group.bench_function(name, |b| {
                b.iter(|| {
                    let desc = student.as_tensor().clone();
                    let ctx = StepContext {
                        descriptors: &desc,
                        teacher_descriptors: None,
                        vars: &bench.vars,
                    };
                    let loss = reg.step_loss(&ctx).unwrap().unwrap();
                    black_box(loss.backward().unwrap());
                    reg.after_backward(&grads, &bench.vars).unwrap();
                    reg.after_optimizer_step(&bench.vars).unwrap();
                })
            }),
            _ => continue,
        };
    }
    group.finish();
}

/// CPU time (user + system, all threads) of this process, from `/proc/self/stat` (Linux, 10 ms
/// ticks). On a shared machine it is far steadier than wall time, which also counts the time
/// other processes hold the cores.
fn process_cpu_time() -> Duration {
    let stat =
        std::fs::read_to_string("/proc/self/stat").expect("this benchmark needs Linux /proc");
    let after_name = &stat[stat.rfind(')').expect("malformed /proc/self/stat") + 1..];
    let fields: Vec<&str> = after_name.split_whitespace().collect();
    // Fields 14 (utime) and 15 (stime) of proc(5); index 0 here is field 3.
    let ticks: u64 = fields[11].parse::<u64>().unwrap() + fields[12].parse::<u64>().unwrap();
    const USER_HZ: u64 = 100;
    Duration::from_millis(ticks * 1000 / USER_HZ)
}

criterion_group!(benches, bench_steps, bench_overhead);
criterion_main!(benches);
