//! Cells of a results table: one `viper train` run each (dataset × method × aggregator × seed),
//! run as subprocesses, `--jobs` at a time, and reused when a finished run with the same config
//! hash exists. Run directories: `target/viper/runs/<profile>/<dataset>/<method>-<agg>-s<seed>-<hash8>`.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{bail, Context};
use viper_runner::run::{RunDir, RunResult, RunSpec};

/// One table cell.
#[derive(Debug, Clone)]
pub struct Cell {
    /// Short dataset name (`nordland`): run directories, logs, tables.
    pub name: String,
    /// Dataset spec given to `viper train --dataset` (a built-in name or a spec file).
    pub dataset: String,
    /// Method name (built-in).
    pub method: String,
    /// `gem` or `netvlad`.
    pub aggregator: String,
    /// Seed.
    pub seed: u64,
    /// Datasets trained after `dataset` (specs as for `dataset`): a multi-dataset run.
    pub more_datasets: Vec<String>,
    /// Initial model (`viper train --init`), e.g. a DINOv2 backbone.
    pub init: Option<viper_runner::run::InitWeights>,
}

/// Where and how cells run.
pub struct Runner {
    /// The `viper` binary.
    pub viper: PathBuf,
    /// Dataset root (holding robotcar/, nordland/, tartanair/).
    pub data_root: PathBuf,
    /// Model profile.
    pub profile: String,
    /// Parallel processes.
    pub jobs: usize,
}

/// The workspace root (xtask's manifest dir is `<root>/xtask`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask lives in the workspace")
        .to_path_buf()
}

/// `target/viper` under the workspace.
pub fn output_dir() -> PathBuf {
    workspace_root().join("target").join("viper")
}

/// Builds the `viper` binary in release mode and returns its path.
pub fn build_viper(workspace: &Path) -> anyhow::Result<PathBuf> {
    eprintln!("building viper (release)…");
    let status = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .args([
            "build",
            "--release",
            "--quiet",
            "-p",
            "viper-runner",
            "--bin",
            "viper",
        ])
        .current_dir(workspace)
        .status()
        .context("running cargo build")?;
    if !status.success() {
        bail!("cargo build of the viper binary failed");
    }
    Ok(workspace.join("target").join("release").join("viper"))
}

/// The synth profile the worlds of a model profile come from: `quick` for `quick`, `default`
/// otherwise.
fn synth_profile(profile: &str) -> &'static str {
    if profile == "quick" {
        "quick"
    } else {
        "default"
    }
}

/// Where the worlds of a model profile are cached: `target/viper/worlds/<profile>-<hash>`, the
/// hash of the synth settings, so worlds made by another revision's settings are never reused.
pub fn worlds_dir(profile: &str) -> PathBuf {
    let kind = synth_profile(profile)
        .parse::<viper_synth::Profile>()
        .expect("a named synth profile");
    let config = serde_json::to_value(viper_synth::SynthConfig::profile(kind, 0))
        .expect("synth config serialises");
    let hash = viper_runner::run::canonical_hash(&config);
    output_dir()
        .join("worlds")
        .join(format!("{profile}-{}", &hash[..8]))
}

/// Generates the synthetic worlds of a profile once (`viper synth`), cached under
/// [`worlds_dir`]; returns the data root.
pub fn ensure_worlds(viper: &Path, profile: &str) -> anyhow::Result<PathBuf> {
    let dir = worlds_dir(profile);
    let complete = ["robotcar", "nordland", "tartanair"]
        .iter()
        .all(|d| dir.join(d).is_dir());
    if complete {
        return Ok(dir);
    }
    let synth_profile = synth_profile(profile);
    eprintln!(
        "generating the {synth_profile} synthetic worlds into {} (once)…",
        dir.display()
    );
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let status = Command::new(viper)
        // --force: a cache folder left incomplete by an interrupted run gets only the missing
        // datasets; the complete ones are kept.
        .args(["synth", "--force", "--profile", synth_profile, "--out"])
        .arg(&dir)
        .status()
        .context("running viper synth")?;
    if !status.success() {
        bail!("viper synth failed");
    }
    Ok(dir)
}

/// A profile as a directory name: a built-in name as is, a profile file by its stem
/// (`/x/tiny-dino.toml` → `tiny-dino`), so run directories stay under `target/viper`.
pub fn profile_tag(profile: &str) -> String {
    let path = Path::new(profile);
    match path.file_stem() {
        Some(stem) if path.extension().is_some() || path.components().count() > 1 => {
            stem.to_string_lossy().into_owned()
        }
        _ => profile.to_string(),
    }
}

/// Whether a profile starts from a `viper pretrain` model: the small VGG profiles, which have
/// no ImageNet weights (`paper` starts from user-supplied torchvision weights, DINOv2 from its
/// own).
pub fn wants_pretraining(profile: &str) -> bool {
    match viper_models::ModelProfile::load(profile) {
        Ok(p) => p.backbone == viper_models::BackboneKind::Vgg19 && p.name != "paper",
        Err(_) => false,
    }
}

/// The pretrained starting model of each aggregator (`viper pretrain`), made once and cached
/// under `target/viper/pretrained/<profile>/<aggregator>-<config hash>.safetensors`; the
/// aggregators missing from the cache are pretrained `jobs` at a time.
pub fn ensure_pretrained(
    viper: &Path,
    profile: &str,
    aggregators: &[String],
    jobs: usize,
    may_train: bool,
) -> anyhow::Result<std::collections::HashMap<String, viper_runner::run::InitWeights>> {
    let dir = output_dir().join("pretrained").join(profile_tag(profile));
    let paths: Vec<(String, PathBuf)> = aggregators
        .iter()
        .map(|agg| {
            // the config `viper pretrain --profile P --aggregator A` trains (seed 0)
            let hash = viper_runner::pretrain::PretrainConfig::new(profile, agg, 0).hash();
            (
                agg.clone(),
                dir.join(format!("{agg}-{}.safetensors", &hash[..12])),
            )
        })
        .collect();
    let missing: Vec<&(String, PathBuf)> = paths.iter().filter(|(_, p)| !p.exists()).collect();
    if !missing.is_empty() && !may_train {
        bail!(
            "no pretrained model at {} (run the task without --collect first, or pass \
             --from-scratch)",
            missing[0].1.display()
        );
    }
    let jobs = jobs.clamp(1, missing.len().max(1));
    let threads = (available_cores() / jobs).max(1).to_string();
    let queue = Mutex::new(missing.into_iter().collect::<VecDeque<_>>());
    let failures = Mutex::new(Vec::<String>::new());
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| loop {
                let Some((agg, path)) = queue.lock().expect("queue lock").pop_front() else {
                    break;
                };
                let t0 = Instant::now();
                eprintln!(
                    "pretraining the {profile} {agg} model (once; cached as {})…",
                    path.display()
                );
                let out = Command::new(viper)
                    .args([
                        "pretrain",
                        "--profile",
                        profile,
                        "--aggregator",
                        agg,
                        "--quiet",
                    ])
                    .arg("--out")
                    .arg(path)
                    .env("RAYON_NUM_THREADS", &threads)
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped())
                    .output();
                match out {
                    Ok(o) if o.status.success() => eprintln!(
                        "pretrained {profile} {agg} in {:.0} s",
                        t0.elapsed().as_secs_f64()
                    ),
                    Ok(o) => failures.lock().expect("failure lock").push(format!(
                        "{agg}: {}",
                        String::from_utf8_lossy(&o.stderr).trim()
                    )),
                    Err(e) => failures
                        .lock()
                        .expect("failure lock")
                        .push(format!("{agg}: {e}")),
                }
            });
        }
    });
    let failures = failures.into_inner().expect("failure lock");
    if !failures.is_empty() {
        bail!("pretraining failed: {}", failures.join("; "));
    }
    paths
        .into_iter()
        .map(|(agg, path)| Ok((agg, viper_runner::run::InitWeights::of(&path)?)))
        .collect()
}

/// Cores this process may use.
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// A command as one POSIX shell line (arguments single-quoted when needed).
pub fn shell_line(cmd: &Command) -> String {
    fn quote(s: &str) -> String {
        let safe = !s.is_empty()
            && s.chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@".contains(c));
        if safe {
            s.to_string()
        } else {
            format!("'{}'", s.replace('\'', "'\\''"))
        }
    }
    std::iter::once(cmd.get_program())
        .chain(cmd.get_args())
        .map(|a| quote(&a.to_string_lossy()))
        .collect::<Vec<_>>()
        .join(" ")
}

impl Runner {
    /// [`profile_tag`] of this runner's profile.
    pub fn profile_tag(&self) -> String {
        profile_tag(&self.profile)
    }

    /// The run spec of a cell (what `viper train` will record).
    pub fn spec(&self, cell: &Cell) -> anyhow::Result<RunSpec> {
        let mut spec = RunSpec {
            dataset: cell.dataset.clone(),
            root: self.data_root.clone(),
            method: viper_runner::method::builtin(&cell.method)?,
            aggregator: cell.aggregator.clone(),
            profile: self.profile.clone(),
            seed: cell.seed,
            checkpoint_every: 0,
            more_datasets: cell
                .more_datasets
                .iter()
                .map(|d| viper_runner::run::DatasetSource {
                    dataset: d.clone(),
                    root: self.data_root.clone(),
                })
                .collect(),
            init: cell.init.clone(),
            memory_scale: 1.0,
        };
        spec.apply_memory_scale()?;
        Ok(spec)
    }

    /// The run directory of a cell.
    pub fn run_dir(&self, cell: &Cell) -> anyhow::Result<PathBuf> {
        let hash = self.spec(cell)?.hash();
        Ok(output_dir()
            .join("runs")
            .join(self.profile_tag())
            .join(&cell.name)
            .join(format!(
                "{}-{}-s{}-{}",
                cell.method,
                cell.aggregator,
                cell.seed,
                &hash[..8]
            )))
    }

    /// The finished result of a cell, if its run directory holds one with the same hash.
    pub fn finished(&self, cell: &Cell) -> anyhow::Result<Option<RunResult>> {
        let dir = RunDir::new(self.run_dir(cell)?);
        if !dir.result().exists() {
            return Ok(None);
        }
        let result = dir.read_result()?;
        Ok((result.spec_hash == self.spec(cell)?.hash()).then_some(result))
    }

    /// The command line that runs (or resumes) a cell: what a cluster job would execute.
    pub fn command(&self, cell: &Cell) -> anyhow::Result<Command> {
        let dir = self.run_dir(cell)?;
        let mut cmd = Command::new(&self.viper);
        cmd.arg("train");
        if RunDir::new(&dir).spec().exists() {
            cmd.arg("--resume").arg(&dir);
        } else {
            cmd.args(["--dataset", &cell.dataset, "--method", &cell.method])
                .args(["--aggregator", &cell.aggregator, "--profile", &self.profile])
                .args(["--seed", &cell.seed.to_string()])
                .arg("--root")
                .arg(&self.data_root)
                .arg("--out")
                .arg(&dir);
            for more in &cell.more_datasets {
                cmd.args(["--dataset", more]);
            }
            if let Some(init) = &cell.init {
                cmd.arg("--init").arg(&init.path);
            }
        }
        let cache = output_dir()
            .join("cache")
            .join(self.profile_tag())
            .join(&cell.name);
        if !RunDir::new(&dir).spec().exists() {
            cmd.arg("--cache-dir").arg(cache);
        }
        cmd.arg("--quiet");
        Ok(cmd)
    }

    /// Runs every cell without a finished result, `jobs` at a time, and returns each cell's
    /// result or why it failed, in the order of `cells`. A failed cell never stops the others,
    /// nor the table: the caller marks it and exits non-zero at the end.
    pub fn run_all(&self, cells: &[Cell]) -> Vec<Result<RunResult, String>> {
        let todo: VecDeque<usize> = (0..cells.len())
            .filter(|&i| matches!(self.finished(&cells[i]), Ok(None) | Err(_)))
            .collect();
        let reused = cells.len() - todo.len();
        if reused > 0 {
            eprintln!("reusing {reused} finished run(s) with matching config hashes");
        }
        let total = todo.len();
        let queue = Mutex::new(todo);
        let failures = Mutex::new(Vec::<(usize, String)>::new());
        let done = std::sync::atomic::AtomicUsize::new(0);
        let start = Instant::now();
        std::thread::scope(|scope| {
            for _ in 0..self.jobs.max(1) {
                scope.spawn(|| loop {
                    let Some(i) = queue.lock().expect("queue lock").pop_front() else { break };
                    let cell = &cells[i];
                    let t0 = Instant::now();
                    let outcome = self.run_one(cell);
                    let n = done.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
                    match outcome {
                        Ok(r) => eprintln!(
                            "[{n}/{total}] {:<10} {:<18} {:<8} seed {}: AP {:.3} ({:.1} s, total {:.0} s)",
                            cell.name, cell.method, cell.aggregator, cell.seed, r.metrics.ap,
                            t0.elapsed().as_secs_f64(), start.elapsed().as_secs_f64()
                        ),
                        Err(e) => {
                            eprintln!(
                                "[{n}/{total}] FAILED {} {} {} seed {}: {e:#}",
                                cell.name, cell.method, cell.aggregator, cell.seed
                            );
                            failures.lock().expect("failure lock").push((i, format!("{e:#}")));
                        }
                    }
                });
            }
        });
        let failures = failures.into_inner().expect("failure lock");
        (0..cells.len())
            .map(|i| {
                if let Some((_, reason)) = failures.iter().find(|(j, _)| *j == i) {
                    return Err(reason.clone());
                }
                match self.finished(&cells[i]) {
                    Ok(Some(r)) => Ok(r),
                    Ok(None) => Err("no matching result.json".to_string()),
                    Err(e) => Err(format!("{e:#}")),
                }
            })
            .collect()
    }

    /// The results of [`Runner::run_all`] when every cell finished, else an error listing the
    /// failed cells.
    pub fn all_finished(
        cells: &[Cell],
        outcomes: Vec<Result<RunResult, String>>,
    ) -> anyhow::Result<Vec<RunResult>> {
        let failed: Vec<String> = (cells.iter().zip(&outcomes))
            .filter_map(|(c, o)| {
                let e = o.as_ref().err()?;
                Some(format!(
                    "{} {} {} seed {}: {e}",
                    c.name, c.method, c.aggregator, c.seed
                ))
            })
            .collect();
        if !failed.is_empty() {
            bail!("{} run(s) failed:\n  {}", failed.len(), failed.join("\n  "));
        }
        Ok(outcomes.into_iter().flatten().collect())
    }

    fn run_one(&self, cell: &Cell) -> anyhow::Result<RunResult> {
        let dir = self.run_dir(cell)?;
        std::fs::create_dir_all(dir.parent().expect("run dirs have a parent"))?;
        let threads = (available_cores() / self.jobs.max(1)).max(1).to_string();
        let mut cmd = self.command(cell)?;
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            // jobs × threads = cores: no process waits on another's spinning workers
            cmd.env("RAYON_NUM_THREADS", threads);
        }
        let out = cmd
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .output()
            .context("starting viper train")?;
        if !out.status.success() {
            let err = String::from_utf8_lossy(&out.stderr);
            let last = err
                .lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("(no message)");
            bail!("{last}");
        }
        self.finished(cell)?.with_context(|| {
            format!(
                "viper train finished but {} has no matching result.json",
                dir.display()
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profile_files_become_their_stem_in_run_directories() {
        let runner = |p: &str| Runner {
            viper: "viper".into(),
            data_root: "/data".into(),
            profile: p.into(),
            jobs: 1,
        };
        assert_eq!(runner("quick").profile_tag(), "quick");
        assert_eq!(runner("dinov2-vits14").profile_tag(), "dinov2-vits14");
        assert_eq!(runner("/x/tiny-dino.toml").profile_tag(), "tiny-dino");
        assert_eq!(runner("profiles/mine.toml").profile_tag(), "mine");
    }

    #[test]
    fn only_the_small_vgg_profiles_start_from_a_pretrained_model() {
        assert!(wants_pretraining("cpu") && wants_pretraining("quick"));
        assert!(
            !wants_pretraining("paper"),
            "paper starts from torchvision weights"
        );
        assert!(!wants_pretraining("dinov2-vits14"));
        assert!(!wants_pretraining("no-such-profile"));
    }

    #[test]
    fn worlds_are_cached_per_profile_and_synth_settings() {
        let (cpu, quick) = (worlds_dir("cpu"), worlds_dir("quick"));
        let name = |p: &Path| p.file_name().unwrap().to_string_lossy().into_owned();
        assert!(name(&cpu).starts_with("cpu-") && name(&quick).starts_with("quick-"));
        // cpu and paper share the default synth settings, quick has its own
        let hash = |p: &Path| name(p).rsplit('-').next().unwrap().to_string();
        assert_eq!(hash(&cpu), hash(&worlds_dir("paper")));
        assert_ne!(hash(&cpu), hash(&quick));
        assert_eq!(hash(&cpu).len(), 8);
    }

    #[test]
    #[cfg(unix)]
    fn run_all_reports_every_failed_cell_instead_of_stopping() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let fake = dir.path().join("viper");
        std::fs::write(
            &fake,
            "#!/bin/sh\necho 'viper: error: disk full' >&2\nexit 2\n",
        )
        .unwrap();
        std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
        // A profile file of its own keeps the (empty) run folders apart from real ones.
        let profile = dir.path().join("xtask-test-failing-cells.toml");
        std::fs::write(
            &profile,
            include_str!("../../crates/viper-models/profiles/quick.toml"),
        )
        .unwrap();
        let runner = Runner {
            viper: fake,
            data_root: dir.path().into(),
            profile: profile.display().to_string(),
            jobs: 2,
        };
        let cell = |seed| Cell {
            name: "nordland".into(),
            dataset: "nordland".into(),
            method: "finetune".into(),
            aggregator: "gem".into(),
            seed,
            more_datasets: Vec::new(),
            init: None,
        };
        let outcomes = runner.run_all(&[cell(0), cell(1), cell(2)]);
        assert_eq!(outcomes.len(), 3);
        for o in &outcomes {
            assert_eq!(
                o.as_ref().err().map(String::as_str),
                Some("viper: error: disk full")
            );
        }
        let _ = std::fs::remove_dir_all(output_dir().join("runs").join("xtask-test-failing-cells"));
    }

    #[test]
    fn shell_line_quotes_only_what_needs_it() {
        let mut cmd = Command::new("/bin/viper");
        cmd.args(["train", "--out", "a b", "it's"]);
        assert_eq!(shell_line(&cmd), "/bin/viper train --out 'a b' 'it'\\''s'");
    }
}
