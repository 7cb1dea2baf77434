//! `cargo xtask cuda-build` and `cargo xtask gpu-check` (issue 12, docs/gpu.md).
//!
//! `cuda-build` needs no CUDA installation and no GPU: it installs NVIDIA's CUDA toolkit pieces
//! from their PyPI wheels under `target/cuda/<version>/` (nvcc and its back end, the runtime
//! and CCCL headers, and the shared libraries the `viper` binary links against), writes the
//! link stub of the driver library that a GPU-less machine lacks, and builds
//! `viper --features cuda` into its own target folder (`cuda-build/` beside the default one),
//! leaving the CPU build untouched. `--cuda-root` uses one's own toolkit instead.
//!
//! `gpu-check` runs that binary's hidden `viper gpu-check` with the toolkit's libraries on the
//! library path. On a GPU machine without Rust, `tests/gpu_check.sh` does the same.

use anyhow::{bail, Context};
use clap::Args;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use crate::cells::workspace_root;

/// The CUDA release the build uses: **13.0** (update 2).
///
/// Why this one: candle-core 0.11.1 links cudarc 0.19.10 with `cuda-version-from-build-system`,
/// and cudarc 0.19.10 knows CUDA 11.4 … 13.4 only (its build script panics on newer nvcc, and
/// PyPI's newest nvcc is already 13.5). Among those, 13.0 is the oldest CUDA 13: the kernels
/// candle-kernels compiles are embedded as PTX, and a driver loads PTX only from an nvcc no
/// newer than itself, so 13.0 PTX (ISA 9.0) runs on every CUDA 13 driver (R580 and later),
/// including the GPU machines this project is lent (CUDA 13.0 driver). It also matches the
/// CUDA 13 runtime libraries PyTorch's wheels bring, which the binary finds at run time.
pub const CUDA_VERSION: &str = "13.0";
/// `CUDARC_CUDA_VERSION` for [`CUDA_VERSION`] (cudarc's `MAJOR0MINOR0` spelling).
const CUDARC_VERSION: &str = "13000";
/// The wheels of [`CUDA_VERSION`] update 2, exact versions (`pip install --no-deps`): what
/// nvcc needs to compile candle-kernels (nvcc, crt, nvvm; runtime and CCCL headers) and the
/// libraries `viper` links against (cudart, cuBLAS, cuRAND, NVRTC).
const CUDA_WHEELS: &[&str] = &[
    "nvidia-cuda-nvcc==13.0.88",
    "nvidia-cuda-crt==13.0.88",
    "nvidia-nvvm==13.0.88",
    "nvidia-cuda-runtime==13.0.96",
    "nvidia-cuda-cccl==13.0.85",
    "nvidia-cublas==13.1.0.3",
    "nvidia-curand==10.4.0.35",
    "nvidia-cuda-nvrtc==13.0.88",
];
/// The folder of the wheels' files inside the pip target (all CUDA 13 wheels share it).
const WHEEL_PREFIX: &str = "nvidia/cu13";
/// The unversioned names the linker looks for, and the sonames the wheels ship.
const LINK_NAMES: &[(&str, &str)] = &[
    ("libcudart.so", "libcudart.so.13"),
    ("libcublas.so", "libcublas.so.13"),
    ("libcublasLt.so", "libcublasLt.so.13"),
    ("libcurand.so", "libcurand.so.10"),
    ("libnvrtc.so", "libnvrtc.so.13"),
];
/// Written last into an installed toolkit folder: its presence means the install finished.
const DONE_MARKER: &str = ".viper-cuda-ready";
/// The GPU architecture compiled for when none is given: 9.0, the H100 / H200.
const DEFAULT_COMPUTE_CAP: &str = "90";

/// Arguments of `cargo xtask cuda-build`.
#[derive(Args, Debug)]
pub struct CudaBuildArgs {
    /// Use this CUDA toolkit (holding bin/nvcc, include/, lib64/ with lib64/stubs/libcuda.so)
    /// instead of installing the pinned wheels.
    #[arg(long)]
    pub cuda_root: Option<PathBuf>,
    /// GPU architecture to compile the kernels for (CUDA_COMPUTE_CAP): 90 for H100/H200, 80
    /// for A100, 89 for L4/RTX 40xx, ...
    #[arg(long, default_value = DEFAULT_COMPUTE_CAP)]
    pub compute_cap: String,
    /// Cargo target folder of the cuda build (default: `cuda-build/` in the cargo target
    /// folder, i.e. `target/cuda-build`, or `$CARGO_TARGET_DIR/cuda-build`).
    #[arg(long)]
    pub target_dir: Option<PathBuf>,
    /// Only install and prepare the toolkit; print the environment, build nothing.
    #[arg(long)]
    pub toolkit_only: bool,
}

/// Arguments of `cargo xtask gpu-check`; everything after `--` goes to `viper gpu-check`.
#[derive(Args, Debug)]
pub struct GpuCheckArgs {
    /// The cuda build's binary (default: the one `cargo xtask cuda-build` made).
    #[arg(long)]
    pub viper_bin: Option<PathBuf>,
    /// The toolkit whose libraries the binary loads (default: the installed pinned one, if any).
    #[arg(long)]
    pub cuda_root: Option<PathBuf>,
    /// Arguments of `viper gpu-check` (e.g. `-- --device cuda:1 --cpu-steps 0`).
    #[arg(last = true)]
    pub rest: Vec<String>,
}

/// The cargo target folder of the cuda build.
fn cuda_target_dir(given: Option<&Path>) -> PathBuf {
    if let Some(dir) = given {
        return dir.to_path_buf();
    }
    let base = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("target"));
    base.join("cuda-build")
}

/// Where the pinned wheels are installed.
fn pinned_install_dir() -> PathBuf {
    workspace_root()
        .join("target")
        .join("cuda")
        .join(CUDA_VERSION)
}

/// The CUDA root (bin/, include/, lib/) inside the pinned install.
fn pinned_root() -> PathBuf {
    pinned_install_dir().join(WHEEL_PREFIX)
}

/// A toolkit ready for candle's build.
struct Toolkit {
    root: PathBuf,
    /// `Some` for the pinned wheels (cudarc is told the version), `None` for one's own
    /// toolkit (cudarc asks its nvcc).
    cudarc_version: Option<&'static str>,
}

impl Toolkit {
    /// The environment candle-kernels (cudaforge: NVCC, CUDA_COMPUTE_CAP) and cudarc
    /// (CUDA_ROOT & co. for the link search, nvcc on PATH or CUDARC_CUDA_VERSION) read.
    fn env(&self, compute_cap: &str) -> Vec<(String, String)> {
        let root = self.root.display().to_string();
        let bin = self.root.join("bin");
        let path = match std::env::var_os("PATH") {
            Some(p) => {
                let mut dirs = vec![bin.clone()];
                dirs.extend(std::env::split_paths(&p));
                std::env::join_paths(dirs)
                    .map(|p| p.to_string_lossy().into_owned())
                    .unwrap_or_else(|_| bin.display().to_string())
            }
            None => bin.display().to_string(),
        };
        let mut env = vec![
            ("CUDA_ROOT".into(), root.clone()),
            ("CUDA_HOME".into(), root.clone()),
            ("CUDA_PATH".into(), root),
            ("NVCC".into(), bin.join("nvcc").display().to_string()),
            ("PATH".into(), path),
            ("CUDA_COMPUTE_CAP".into(), compute_cap.to_string()),
        ];
        if let Some(v) = self.cudarc_version {
            env.push(("CUDARC_CUDA_VERSION".into(), v.into()));
        }
        // candle-kernels also compiles llama.cpp's quantized matmul / MoE kernels (`mmq_*`,
        // `moe_*`) to sm_XX machine code in a static library that viper never calls, and they
        // are the slow part of the build (minutes each on 2 cores). ptxas at -O0 shortens
        // that, and touches nothing viper runs: its kernels are PTX (`--ptx` runs no ptxas; the driver compiles
        // them at load time with full optimisation).
        let mut flags = std::env::var("NVCC_APPEND_FLAGS").unwrap_or_default();
        if !flags.contains("-Xptxas") {
            flags = format!("{flags} -Xptxas -O0").trim().to_string();
        }
        env.push(("NVCC_APPEND_FLAGS".into(), flags));
        env
    }
}

/// Runs `cargo xtask cuda-build`.
pub fn build(args: CudaBuildArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let toolkit = match &args.cuda_root {
        Some(root) => own_toolkit(root)?,
        None => pinned_toolkit()?,
    };
    let env = toolkit.env(&args.compute_cap);
    if args.toolkit_only {
        println!("toolkit ready; the cuda build's environment:");
        for (k, v) in &env {
            println!("export {k}={}", shell_quote(v));
        }
        return Ok(());
    }
    let target_dir = cuda_target_dir(args.target_dir.as_deref());
    println!(
        "building viper --features cuda (CUDA {}, compute capability {}) into {} ...",
        match toolkit.cudarc_version {
            Some(_) => CUDA_VERSION.to_string(),
            None => format!("of {}", toolkit.root.display()),
        },
        args.compute_cap,
        target_dir.display()
    );
    let build_started = Instant::now();
    let status = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .args([
            "build",
            "--release",
            "--locked",
            "-p",
            "viper-runner",
            "--features",
            "cuda",
            "--bin",
            "viper",
        ])
        .arg("--target-dir")
        .arg(&target_dir)
        .envs(env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
        // A stripped binary without debug info: it is carried to GPU machines.
        .env("CARGO_PROFILE_RELEASE_STRIP", "symbols")
        .env("CARGO_PROFILE_RELEASE_DEBUG", "false")
        .current_dir(workspace_root())
        .status()
        .context("cannot run cargo")?;
    if !status.success() {
        bail!(
            "cargo build --features cuda failed (see above); the toolkit is {} — a cudarc panic \
             about the CUDA version means that nvcc is not one of 11.4 … 13.4",
            toolkit.root.display()
        );
    }
    let bin = target_dir.join("release").join("viper");
    let size = std::fs::metadata(&bin).map(|m| m.len()).unwrap_or(0);
    println!(
        "built {} ({:.1} MB) in {:.0} s (cargo build {:.0} s)",
        bin.display(),
        size as f64 / 1e6,
        started.elapsed().as_secs_f64(),
        build_started.elapsed().as_secs_f64()
    );
    println!(
        "check it on a GPU: cargo xtask gpu-check (or tests/gpu_check.sh {})",
        bin.display()
    );
    Ok(())
}

fn shell_quote(s: &str) -> String {
    if s.chars()
        .all(|c| c.is_ascii_alphanumeric() || "/._-:=+,".contains(c))
    {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

/// One's own toolkit: it must have nvcc; cudarc reads its version from `nvcc --version`.
fn own_toolkit(root: &Path) -> anyhow::Result<Toolkit> {
    let root = root
        .canonicalize()
        .with_context(|| format!("--cuda-root {}: no such folder", root.display()))?;
    let nvcc = root.join("bin").join("nvcc");
    if !nvcc.is_file() {
        bail!(
            "--cuda-root {}: no bin/nvcc there (give the toolkit's root, e.g. /usr/local/cuda)",
            root.display()
        );
    }
    let out = Command::new(&nvcc)
        .arg("--version")
        .output()
        .with_context(|| format!("cannot run {}", nvcc.display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let release = text
        .lines()
        .find_map(|l| l.split("release ").nth(1))
        .and_then(|r| r.split(',').next())
        .unwrap_or("?")
        .to_string();
    println!("using the CUDA {release} toolkit at {}", root.display());
    Ok(Toolkit {
        root,
        cudarc_version: None,
    })
}

/// The pinned wheels, installed once under `target/cuda/<version>/`.
fn pinned_toolkit() -> anyhow::Result<Toolkit> {
    let dir = pinned_install_dir();
    let root = pinned_root();
    if dir.join(DONE_MARKER).is_file() {
        println!(
            "CUDA {CUDA_VERSION} toolkit: {} (installed)",
            root.display()
        );
    } else {
        install_wheels(&dir)?;
        prepare_root(&root)?;
        std::fs::write(dir.join(DONE_MARKER), CUDA_WHEELS.join("\n") + "\n")
            .with_context(|| format!("cannot write into {}", dir.display()))?;
    }
    Ok(Toolkit {
        root,
        cudarc_version: Some(CUDARC_VERSION),
    })
}

/// `python3 -m pip install --no-deps --target DIR <the wheels>`, into a fresh folder that is
/// renamed into place only once pip succeeded.
fn install_wheels(dir: &Path) -> anyhow::Result<()> {
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    match Command::new(&python)
        .args(["-m", "pip", "--version"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
    {
        Err(_) => bail!(
            "cuda-build installs the CUDA toolkit from PyPI with pip, but `{python}` was not found: \
             install Python 3 with pip (e.g. `apt-get install python3-pip`), set PYTHON, or give \
             your own toolkit with --cuda-root"
        ),
        Ok(s) if !s.success() => bail!(
            "cuda-build installs the CUDA toolkit from PyPI with pip, but `{python} -m pip` does not \
             work: install pip (e.g. `apt-get install python3-pip` or `{python} -m ensurepip`), or \
             give your own toolkit with --cuda-root"
        ),
        Ok(_) => {}
    }
    let parent = dir.parent().context("the toolkit folder has no parent")?;
    std::fs::create_dir_all(parent)
        .with_context(|| format!("cannot create {}", parent.display()))?;
    let name = dir.file_name().unwrap_or_default().to_string_lossy();
    let partial = parent.join(format!("{name}.partial"));
    if partial.exists() {
        std::fs::remove_dir_all(&partial)
            .with_context(|| format!("cannot remove {}", partial.display()))?;
    }
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("cannot remove {}", dir.display()))?;
    }
    println!(
        "installing CUDA {CUDA_VERSION} from PyPI into {} (about 0.8 GB of wheels, 1.1 GB installed):",
        dir.display()
    );
    for w in CUDA_WHEELS {
        println!("  {w}");
    }
    let t = Instant::now();
    let out = Command::new(&python)
        .args([
            "-m",
            "pip",
            "install",
            "--no-deps",
            "--only-binary=:all:",
            "--disable-pip-version-check",
            "--no-warn-script-location",
            "--quiet",
            "--target",
        ])
        .arg(&partial)
        .args(CUDA_WHEELS)
        .stdout(Stdio::inherit())
        .stderr(Stdio::piped())
        .output()
        .with_context(|| format!("cannot run {python} -m pip"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let offline = [
            "NewConnectionError",
            "Temporary failure in name resolution",
            "Network is unreachable",
            "Could not fetch URL",
            "ConnectTimeout",
            "ReadTimeout",
            "No matching distribution",
            "ProxyError",
        ]
        .iter()
        .any(|s| err.contains(s));
        let _ = std::fs::remove_dir_all(&partial);
        bail!(
            "pip could not install the CUDA {CUDA_VERSION} wheels{}:\n{}\n\
             (alternatively: cargo xtask cuda-build --cuda-root /usr/local/cuda)",
            if offline {
                " — PyPI is not reachable from here (offline, or a proxy is needed)"
            } else {
                ""
            },
            err.trim()
        );
    }
    std::fs::rename(&partial, dir)
        .with_context(|| format!("cannot move {} to {}", partial.display(), dir.display()))?;
    println!("  installed in {:.0} s", t.elapsed().as_secs_f64());
    Ok(())
}

/// Makes the wheels' tree look like a toolkit to the linker: unversioned `lib*.so` names,
/// and `lib/stubs/libcuda.so` (the driver library: a GPU machine's driver brings the real
/// `libcuda.so.1`; the wheels do not ship it).
fn prepare_root(root: &Path) -> anyhow::Result<()> {
    let lib = root.join("lib");
    for (name, soname) in LINK_NAMES {
        if !lib.join(soname).is_file() {
            bail!(
                "{}: {soname} missing from the installed wheels",
                lib.display()
            );
        }
        let link = lib.join(name);
        let _ = std::fs::remove_file(&link);
        symlink(soname, &link).with_context(|| format!("cannot create {}", link.display()))?;
    }
    let stubs = lib.join("stubs");
    std::fs::create_dir_all(&stubs)?;
    let symbols = driver_symbols()?;
    let source = stubs.join("libcuda-stub.c");
    let mut text = String::from(
        "/* Link stub of the CUDA driver library, written by `cargo xtask cuda-build`: every\n   \
         symbol cudarc's driver bindings can call, as an empty function. It only lets the\n   \
         linker resolve them; at run time the driver's real libcuda.so.1 is loaded. */\n",
    );
    for s in &symbols {
        text.push_str(&format!("void {s}(void) {{}}\n"));
    }
    std::fs::write(&source, text)?;
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let out = Command::new(&cc)
        .args(["-shared", "-fPIC", "-Wl,-soname,libcuda.so.1", "-o"])
        .arg(stubs.join("libcuda.so"))
        .arg(&source)
        .output()
        .with_context(|| {
            format!("cannot run the C compiler `{cc}` (needed for the driver's link stub; set CC)")
        })?;
    if !out.status.success() {
        bail!(
            "compiling the libcuda link stub failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    println!(
        "  link names in {} and a libcuda.so link stub ({} symbols)",
        lib.display(),
        symbols.len()
    );
    Ok(())
}

#[cfg(unix)]
fn symlink(target: &str, link: &Path) -> std::io::Result<()> {
    std::os::unix::fs::symlink(target, link)
}

#[cfg(not(unix))]
fn symlink(_target: &str, _link: &Path) -> std::io::Result<()> {
    Err(std::io::Error::other(
        "the pinned CUDA wheels are for Linux; elsewhere use --cuda-root",
    ))
}

/// The driver functions cudarc's bindings name (`load::<_F>("cu…")` in its
/// `src/driver/sys/mod.rs`), read from the cudarc source cargo resolved for the cuda build.
fn driver_symbols() -> anyhow::Result<Vec<String>> {
    let out = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .args([
            "metadata",
            "--format-version",
            "1",
            "--locked",
            "--features",
            "viper-runner/cuda",
        ])
        .current_dir(workspace_root())
        .stderr(Stdio::inherit())
        .output()
        .context("cannot run cargo metadata")?;
    if !out.status.success() {
        bail!("cargo metadata --features viper-runner/cuda failed");
    }
    let meta: serde_json::Value =
        serde_json::from_slice(&out.stdout).context("cargo metadata: not JSON")?;
    let manifest = meta["packages"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|p| p["name"] == "cudarc")
        .and_then(|p| p["manifest_path"].as_str())
        .context("cargo metadata: cudarc is not in the cuda build's dependencies")?;
    let source = Path::new(manifest)
        .parent()
        .context("cudarc's manifest has no folder")?
        .join("src/driver/sys/mod.rs");
    let text = std::fs::read_to_string(&source)
        .with_context(|| format!("cannot read {}", source.display()))?;
    let symbols = symbols_in(&text);
    if symbols.len() < 100 {
        bail!(
            "{}: found only {} driver symbols; cudarc's layout changed",
            source.display(),
            symbols.len()
        );
    }
    Ok(symbols)
}

/// The sorted, distinct names in every `load::<_F>("NAME")` of `text`.
fn symbols_in(text: &str) -> Vec<String> {
    let mut out: Vec<String> = text
        .split("load::<_F>(\"")
        .skip(1)
        .filter_map(|rest| rest.split('"').next())
        .filter(|s| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'))
        .map(str::to_string)
        .collect();
    out.sort();
    out.dedup();
    out
}

/// Runs `cargo xtask gpu-check`.
pub fn gpu_check(args: GpuCheckArgs) -> anyhow::Result<()> {
    let bin = match &args.viper_bin {
        Some(b) => b.clone(),
        None => cuda_target_dir(None).join("release").join("viper"),
    };
    if !bin.is_file() {
        bail!(
            "{}: no cuda build of viper; run `cargo xtask cuda-build` first (or give --viper-bin)",
            bin.display()
        );
    }
    let root = args.cuda_root.clone().unwrap_or_else(pinned_root);
    let mut lib_dirs = vec![root.join("lib"), root.join("lib64")];
    lib_dirs.retain(|d| d.is_dir());
    if let Some(p) = std::env::var_os("LD_LIBRARY_PATH") {
        lib_dirs.extend(std::env::split_paths(&p));
    }
    let ld = std::env::join_paths(&lib_dirs).context("LD_LIBRARY_PATH")?;
    let status = Command::new(&bin)
        .arg("gpu-check")
        .args(&args.rest)
        .env("LD_LIBRARY_PATH", ld)
        .current_dir(workspace_root())
        .status()
        .with_context(|| format!("cannot run {}", bin.display()))?;
    if !status.success() {
        bail!(
            "viper gpu-check failed (exit {}): see above",
            status
                .code()
                .map_or("signal".to_string(), |c| c.to_string())
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn driver_symbols_are_read_from_cudarc_style_bindings() {
        let text = r#"let _f = _S.get_or_init(|| unsafe { load::<_F>("cuInit") });
            load::<_F>("cuCtxCreate_v4") x load::<_F>("cuInit") load::<_F>("bad name")"#;
        assert_eq!(symbols_in(text), ["cuCtxCreate_v4", "cuInit"]);
    }

    #[test]
    fn the_pinned_wheels_are_all_of_one_cuda_release() {
        for w in CUDA_WHEELS {
            let (name, version) = w.split_once("==").unwrap();
            assert!(name.starts_with("nvidia-"), "{w}");
            // cuBLAS and cuRAND have their own numbering; every other wheel is the CUDA release.
            if !["nvidia-cublas", "nvidia-curand"].contains(&name) {
                assert!(version.starts_with(&format!("{CUDA_VERSION}.")), "{w}");
            }
        }
        assert_eq!(CUDARC_VERSION, CUDA_VERSION.replace('.', "0") + "0");
    }

    #[test]
    fn the_cuda_build_has_its_own_target_folder() {
        let dir = cuda_target_dir(None);
        assert!(dir.ends_with("cuda-build"), "{}", dir.display());
        assert_eq!(cuda_target_dir(Some(Path::new("/x"))), PathBuf::from("/x"));
    }
}
