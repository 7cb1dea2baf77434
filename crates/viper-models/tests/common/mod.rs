//! Helpers shared by the integration tests: tiny profiles, a scalar loss, and an f64
//! central-difference gradient checker.
#![allow(dead_code)]

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use viper_models::profile::{BackboneKind, Facet, FfnKind, ModelProfile, VitProfile};

/// A VGG profile with the given widths, a tiny 32×32 input (2×2 feature map).
pub fn tiny_vgg(channels: [usize; 5], d: usize, hidden: usize, k: usize) -> ModelProfile {
    ModelProfile {
        name: "tiny".into(),
        backbone: BackboneKind::Vgg19,
        input_height: 32,
        input_width: 32,
        channels,
        descriptor_dim: d,
        mlp_hidden: hidden,
        netvlad_clusters: k,
        netvlad_normalize_input: false,
        vit: None,
        memory_scale: 1.0,
    }
}

/// A trainable 3-block ViT (D = 8, 2 heads) on a 12×16 input: a 3×4 patch grid from a 3×3
/// position grid, so the (non-square) interpolation is on the gradient path.
pub fn tiny_vit(facet: Facet, ffn: FfnKind) -> ModelProfile {
    ModelProfile {
        name: "tiny-vit".into(),
        backbone: BackboneKind::Dinov2,
        input_height: 12,
        input_width: 16,
        channels: [0; 5],
        descriptor_dim: 5,
        mlp_hidden: 6,
        netvlad_clusters: 3,
        netvlad_normalize_input: true,
        vit: Some(VitProfile {
            patch_size: 4,
            embed_dim: 8,
            depth: 3,
            num_heads: 2,
            ffn_hidden: 12,
            ffn,
            pos_grid: 3,
            layer: 1,
            facet,
            trainable: true,
            imagenet_normalize: true,
        }),
        memory_scale: 1.0,
    }
}

/// Seeded uniform [0,1) tensor.
pub fn rand_tensor(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| rng.random::<f64>()).collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// A loss that sees every output coordinate with a different weight: Σ r ⊙ g + 0.1 Σ g².
pub fn weighted_loss(g: &Tensor, seed: u64) -> Tensor {
    let r = (rand_tensor(g.dims(), seed, g.dtype()) - 0.5).unwrap();
    ((g * r).unwrap().sum_all().unwrap() + (g.sqr().unwrap().sum_all().unwrap() * 0.1).unwrap())
        .unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

fn set_coord(var: &Var, base: &[f64], i: usize, value: f64) {
    let mut v = base.to_vec();
    v[i] = value;
    let t = Tensor::from_vec(v, var.dims(), &Device::Cpu)
        .unwrap()
        .to_dtype(var.dtype())
        .unwrap();
    var.set(&t).unwrap();
}

/// Compare autograd with central differences (h = 1e-5, f64) on `per_var` seeded
/// coordinates of every var. Panics with the worst offender when the relative error
/// exceeds `tol` (and the absolute error 1e-7). Returns the number of coordinates checked.
pub fn check_gradients(
    loss: &dyn Fn() -> Tensor,
    vars: &[(String, Var)],
    per_var: usize,
    tol: f64,
) -> usize {
    let grads = loss().backward().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let h = 1e-5;
    let mut checked = 0;
    for (name, var) in vars {
        let base: Vec<f64> = var
            .flatten_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_vec1()
            .unwrap();
        let g: Vec<f64> = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"))
            .flatten_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_vec1()
            .unwrap();
        for _ in 0..per_var.min(base.len()) {
            let i = rng.random_range(0..base.len());
            set_coord(var, &base, i, base[i] + h);
            let up = scalar(&loss());
            set_coord(var, &base, i, base[i] - h);
            let down = scalar(&loss());
            set_coord(var, &base, i, base[i]);
            let fd = (up - down) / (2.0 * h);
            // relative error, with an absolute floor for gradients that are ~0 (FD noise ~1e-9)
            let err = (fd - g[i]).abs() / fd.abs().max(g[i].abs()).max(1e-12);
            assert!(
                err < tol || (fd - g[i]).abs() < 1e-7,
                "{name}[{i}]: autograd {} vs finite difference {fd} (rel. err {err:.2e})",
                g[i]
            );
            checked += 1;
        }
    }
    checked
}

/// Assert every var has a gradient that is finite and not identically zero.
pub fn assert_all_gradients(loss: &Tensor, vars: &[(String, Var)], what: &str) {
    assert!(!vars.is_empty(), "{what}: no trainable variables");
    let grads = loss.backward().unwrap();
    for (name, var) in vars {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{what}: {name} gets no gradient"));
        let v: Vec<f64> = g
            .flatten_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(
            v.iter().all(|x| x.is_finite()),
            "{what}: {name} has a non-finite gradient"
        );
        assert!(
            v.iter().any(|&x| x != 0.0),
            "{what}: {name} has an all-zero gradient"
        );
    }
}
