//! Self-contained policies. A bundle is a directory with everything planning needs and no
//! training data: the resolved config (the network spelled out field by field, data-derived
//! constants such as Square's `σ_p` filled in), the evaluation weights, the normalisation, the
//! proxy atlas and the trainer state, under `manifest.json`, which names the format version
//! and the size and SHA-256 of every file. Every checkpoint directory is a bundle;
//! [`export_bundle`] copies one out of a run.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::tensor::Device;
use msfm_data::Normalization;
use msfm_flow::{ContractionSchedule, Solver, StepRule};
use msfm_geometry::{AffineProxyAtlas, ProxyGeometry};
use msfm_nn::HostUnet;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::checkpoint::{STATE_FILE, TrainerState, Which, existing_dir};
use crate::config::{ExperimentConfig, GeometrySection};
use crate::error::{TrainError, pretty_json};
use crate::experiment::{Flow, Prior, init_network};
use crate::metrics::{read_json, write_atomic};
use crate::network::VelocityNet;
use crate::task::{Deployment, ExperimentGeometry, Task};
use msfm_run::{ATLAS_CACHE, CONFIG_FILE, NORMALIZATION_FILE};

/// The bundle layout this msfm writes and reads.
pub const BUNDLE_FORMAT: &str = "msfm-policy/1";
/// The manifest's file name.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The file of the training data's digests (SHA-256 by path).
pub const DATA_FILE: &str = "data.json";

/// Size and SHA-256 of one file of a bundle.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub struct FileDigest {
    /// Length in bytes.
    pub bytes: u64,
    /// Lowercase hex SHA-256 of the contents.
    pub sha256: String,
}

impl FileDigest {
    fn of(bytes: &[u8]) -> Self {
        Self { bytes: bytes.len() as u64, sha256: hex(&Sha256::digest(bytes)) }
    }
}

/// `manifest.json`: what a bundle holds and how to check it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`BUNDLE_FORMAT`].
    pub format: String,
    /// The msfm version that wrote it.
    pub msfm_version: String,
    /// The file of evaluation weights (the EMA when the run keeps one).
    pub weights: String,
    /// Training step of those weights.
    pub step: usize,
    /// With epoch batches: the epoch that step completes.
    pub epoch: Option<usize>,
    /// Every file planning reads, by name.
    pub files: BTreeMap<String, FileDigest>,
}

impl Manifest {
    /// A manifest for the `weights` file over the `known` digests and those of `names` (files
    /// of `dir`, read and digested here).
    fn of(
        dir: &Path,
        weights: &str,
        step: usize,
        epoch: Option<usize>,
        known: BTreeMap<String, FileDigest>,
        names: &[&str],
    ) -> Result<Self, TrainError> {
        let mut files = known;
        for name in names {
            let path = dir.join(name);
            let bytes = std::fs::read(&path).map_err(|e| TrainError::io(&path, e))?;
            files.insert((*name).to_string(), FileDigest::of(&bytes));
        }
        Ok(Self {
            format: BUNDLE_FORMAT.into(),
            msfm_version: env!("CARGO_PKG_VERSION").into(),
            weights: weights.into(),
            step,
            epoch,
            files,
        })
    }

    /// One SHA-256 over every file's name and digest: the identity of the policy.
    pub fn fingerprint(&self) -> String {
        let mut hasher = Sha256::new();
        for (name, digest) in &self.files {
            hasher.update(format!("{name} {} {}\n", digest.bytes, digest.sha256));
        }
        hex(&hasher.finalize())
    }

    /// A bundle is a closed box: every name the manifest lists is a plain file name of a
    /// regular file in `dir` (no path, no link), and `dir` holds nothing it does not list. Checked
    /// before any listed file is read, so a manifest cannot point msfm at a file elsewhere.
    fn check_confined(&self, dir: &Path) -> Result<(), TrainError> {
        let refuse = |path: PathBuf, message: String| Err(TrainError::Checkpoint { path, message });
        let manifest_path = dir.join(MANIFEST_FILE);
        for name in self.files.keys() {
            let plain = matches!(Path::new(name).components().collect::<Vec<_>>()[..], [std::path::Component::Normal(n)] if n == name.as_str());
            if !plain || name == MANIFEST_FILE {
                return refuse(
                    manifest_path,
                    format!(
                        "files lists {name:?}: a bundle lists plain file names of its own directory"
                    ),
                );
            }
            let file = dir.join(name);
            match std::fs::symlink_metadata(&file) {
                Ok(meta) if meta.file_type().is_file() => {}
                Ok(_) => return refuse(file, "a link or directory where the manifest lists a file: a bundle holds its own files".into()),
                Err(e) => return Err(TrainError::io(&file, e)),
            }
        }
        for entry in std::fs::read_dir(dir).map_err(|e| TrainError::io(dir, e))? {
            let entry = entry.map_err(|e| TrainError::io(dir, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if name != MANIFEST_FILE && !self.files.contains_key(&name) {
                return refuse(
                    entry.path(),
                    "not listed in manifest.json: a bundle holds only the files it vouches for"
                        .into(),
                );
            }
        }
        Ok(())
    }

    /// Reads `dir/manifest.json` and checks its format and every file it lists; errors name the
    /// file at fault.
    pub fn verify(dir: &Path) -> Result<Self, TrainError> {
        let path = dir.join(MANIFEST_FILE);
        if !path.exists() {
            return Err(TrainError::Checkpoint {
                path,
                message: "no manifest: not a policy bundle, and nothing vouches for its files (msfm writes a manifest only over \
                          weights it holds itself, so a checkpoint without one is not read)"
                    .into(),
            });
        }
        let manifest: Self = read_json(&path)?;
        if manifest.format != BUNDLE_FORMAT {
            return Err(TrainError::Checkpoint {
                path,
                message: format!(
                    "format = {:?}: this msfm reads {BUNDLE_FORMAT:?}",
                    manifest.format
                ),
            });
        }
        for required in [CONFIG_FILE, STATE_FILE, manifest.weights.as_str()] {
            if !manifest.files.contains_key(required) {
                return Err(TrainError::Checkpoint {
                    path: path.clone(),
                    message: format!("files does not list {required}"),
                });
            }
        }
        manifest.check_confined(dir)?;
        for (name, expected) in &manifest.files {
            let file = dir.join(name);
            let bytes = std::fs::read(&file).map_err(|e| TrainError::io(&file, e))?;
            let found = FileDigest::of(&bytes);
            if &found != expected {
                return Err(TrainError::Checkpoint {
                    path: file,
                    message: format!(
                        "content fingerprint mismatch: the manifest says {} bytes with SHA-256 {}, the file has {} bytes with {}",
                        expected.bytes, expected.sha256, found.bytes, found.sha256
                    ),
                });
            }
        }
        // The step is the manifest's own claim; state.json's, digested above, must agree.
        let state: TrainerState = read_json(&dir.join(STATE_FILE))?;
        if state.step != manifest.step {
            return Err(TrainError::Checkpoint {
                path,
                message: format!(
                    "step = {}, but the state.json it vouches for is at step {}",
                    manifest.step, state.step
                ),
            });
        }
        Ok(manifest)
    }
}

/// The digests of the files `config`'s data comes from, by path; a directory (the Push-T
/// zarr store) by each file under it.
fn data_digests(config: &ExperimentConfig) -> Result<BTreeMap<String, FileDigest>, TrainError> {
    let mut digests = BTreeMap::new();
    let mut pending = config.data.section().data_files();
    while let Some(path) = pending.pop() {
        if path.is_dir() {
            for entry in std::fs::read_dir(&path).map_err(|e| TrainError::io(&path, e))? {
                pending.push(entry.map_err(|e| TrainError::io(&path, e))?.path());
            }
        } else {
            let bytes = std::fs::read(&path).map_err(|e| TrainError::io(&path, e))?;
            digests.insert(path.display().to_string(), FileDigest::of(&bytes));
        }
    }
    Ok(digests)
}

/// Refuses data that is not what a run trained on (`recorded`), naming the first file that
/// changed, went missing or is new.
fn same_data(
    recorded: &BTreeMap<String, FileDigest>,
    now: &BTreeMap<String, FileDigest>,
) -> Result<(), TrainError> {
    let changed = |name: &str, message: String| {
        Err(TrainError::RunFile { path: PathBuf::from(name), message })
    };
    for (name, then) in recorded {
        match now.get(name) {
            Some(found) if found == then => {}
            Some(found) => {
                return changed(
                    name,
                    format!(
                        "changed since the run trained on it ({} bytes with SHA-256 {} then, {} bytes with {} now); restore it, or \
                         train on it in a new run",
                        then.bytes, then.sha256, found.bytes, found.sha256
                    ),
                );
            }
            None => {
                return changed(name, "the run trained on this data file, which is gone".into());
            }
        }
    }
    match now.keys().find(|name| !recorded.contains_key(*name)) {
        Some(name) => changed(
            name,
            "a data file the run did not train on; restore the data it did, or start a new run"
                .into(),
        ),
        None => Ok(()),
    }
}

/// Refuses to measure a policy on data other than what its run trained on: the checkpoint in
/// `dir` with `manifest` records the data's digests ([`DATA_FILE`], absent in runs from before
/// them), and `config` says where the data is now.
pub(crate) fn check_data(
    dir: &Path,
    manifest: &Manifest,
    config: &ExperimentConfig,
) -> Result<(), TrainError> {
    if !manifest.files.contains_key(DATA_FILE) {
        return Ok(());
    }
    same_data(&read_json(&dir.join(DATA_FILE))?, &data_digests(config)?)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The files a bundle holds beside its weights and state, made once per run: the config with
/// every data-derived value resolved and the network expanded, the normalisation, the atlas.
#[derive(Clone, Debug)]
pub(crate) struct BundleFiles {
    /// (file name, contents).
    pub files: Vec<(&'static str, Vec<u8>)>,
    /// Their digests, computed once: the atlas alone is megabytes, and every save lists it.
    digests: BTreeMap<String, FileDigest>,
    /// The resolved config, as `config.toml` holds it.
    resolved: ExperimentConfig,
    /// The digests of the data files, as [`DATA_FILE`] holds them.
    data: BTreeMap<String, FileDigest>,
}

impl BundleFiles {
    /// The bundle files of a run of `config` on `task` with `geometry`; the atlas bytes are the
    /// run directory's cache file.
    pub fn of(
        config: &ExperimentConfig,
        task: &dyn Task,
        geometry: &ExperimentGeometry,
        run_dir: &Path,
    ) -> Result<Self, TrainError> {
        let mut resolved = config.clone();
        resolved.data = task.resolved(&config.data);
        resolved.model = config.model.expanded(config.data.state_dim(), config.data.cond_dim())?;
        let mut files = vec![(CONFIG_FILE, resolved.to_toml()?.into_bytes())];
        if let Some(normalization) = task.normalization() {
            files.push((
                NORMALIZATION_FILE,
                pretty_json(&run_dir.join(NORMALIZATION_FILE), normalization)?.into_bytes(),
            ));
        }
        if let ExperimentGeometry::Proxies(_) = geometry {
            let path = run_dir.join(ATLAS_CACHE);
            files.push((ATLAS_CACHE, std::fs::read(&path).map_err(|e| TrainError::io(&path, e))?));
        }
        let data = data_digests(config)?;
        if !data.is_empty() {
            files.push((DATA_FILE, pretty_json(&run_dir.join(DATA_FILE), &data)?.into_bytes()));
        }
        let digests = files
            .iter()
            .map(|(name, bytes)| ((*name).to_string(), FileDigest::of(bytes)))
            .collect();
        Ok(Self { files, digests, resolved, data })
    }

    /// Writes the files into `dir` and the manifest over them, the state and every weight file
    /// there (the evaluation `weights`, and in `last` the live weights and the optimizer, so a
    /// resume checks what it continues from).
    pub fn write(
        &self,
        dir: &Path,
        weights: &str,
        step: usize,
        epoch: Option<usize>,
    ) -> Result<(), TrainError> {
        for (name, contents) in &self.files {
            std::fs::write(dir.join(name), contents)
                .map_err(|e| TrainError::io(dir.join(name), e))?;
        }
        let mut names = vec![STATE_FILE, weights];
        names.extend(
            WEIGHT_FILES.iter().filter(|name| **name != weights && dir.join(name).is_file()),
        );
        let manifest = Manifest::of(dir, weights, step, epoch, self.digests.clone(), &names)?;
        let text = pretty_json(&dir.join(MANIFEST_FILE), &manifest)?;
        std::fs::write(dir.join(MANIFEST_FILE), text)
            .map_err(|e| TrainError::io(dir.join(MANIFEST_FILE), e))
    }

    /// Checks that the checkpoint in `dir` belongs to this run: the same method, data, geometry,
    /// paths, prior and network (the training schedule may change, to extend a run), and the same
    /// data fingerprint (normalisation and atlas digests). The error names what differs.
    pub fn check_same_run(&self, dir: &Path, manifest: &Manifest) -> Result<(), TrainError> {
        let theirs = ExperimentConfig::load_resolved(&dir.join(CONFIG_FILE))?;
        let ours = &self.resolved;
        let unrooted = |c: &ExperimentConfig| c.data.with_root(None);
        let differs = [
            ("experiment.method", theirs.experiment.method != ours.experiment.method),
            ("data", unrooted(&theirs) != unrooted(ours)),
            ("geometry", theirs.geometry != ours.geometry),
            ("path", theirs.path != ours.path),
            ("prior", theirs.prior != ours.prior),
            ("model", theirs.model != ours.model),
        ];
        if let Some((section, _)) = differs.iter().find(|(_, d)| *d) {
            return Err(TrainError::Checkpoint {
                path: dir.join(CONFIG_FILE),
                message: format!(
                    "written by another run: its [{section}] differs from this run's config (method {:?} there, {:?} here)",
                    theirs.experiment.method, ours.experiment.method
                ),
            });
        }
        if manifest.files.contains_key(DATA_FILE) {
            same_data(&read_json(&dir.join(DATA_FILE))?, &self.data)?;
        }
        for name in [NORMALIZATION_FILE, ATLAS_CACHE] {
            if let (Some(theirs), Some(ours)) = (manifest.files.get(name), self.digests.get(name))
                && theirs != ours
            {
                return Err(TrainError::Checkpoint {
                    path: dir.join(name),
                    message: format!(
                        "written for other data: its {name} has SHA-256 {}, this run's data gives {}",
                        theirs.sha256, ours.sha256
                    ),
                });
            }
        }
        Ok(())
    }
}

/// The weight files a checkpoint can hold.
const WEIGHT_FILES: [&str; 3] = ["model.bpk", "ema.bpk", "optimizer.bpk"];

/// A policy loaded from a bundle alone: plans for raw observations with no data at hand.
pub struct Deployed {
    /// The resolved config the bundle carries.
    pub config: ExperimentConfig,
    /// The manifest it was checked against.
    pub manifest: Manifest,
    /// The trainer state at the saved step (selection metric and value).
    pub state: TrainerState,
    /// MSFM's geometry (FM is measured against it too).
    pub geometry: ExperimentGeometry,
    /// `p₀`.
    pub prior: Prior,
    /// `α`, `q⊥`.
    pub schedule: ContractionSchedule,
    /// Observations in, commands out.
    pub deployment: Box<dyn Deployment>,
    /// The normalisation it was trained under, for demonstration data.
    pub normalization: Option<Normalization>,
    network: VelocityNet,
    /// `network`'s host copy, made once for all plans ([`VelocityNet::host_copy`]).
    host: Option<HostUnet>,
    device: Device,
}

/// How often [`Deployed::open_checkpoint`] resolves a checkpoint again after its version
/// vanished mid-read; each time means the training saved twice during one read.
const REOPEN_ATTEMPTS: usize = 100;

impl Deployed {
    /// Loads `which` checkpoint of the run in `run_dir`. A training run keeps the version before
    /// its newest for readers inside it, but a reader slower than two saves can find its version
    /// deleted under it; it then resolves the link again and reads the newer, whole version.
    pub fn open_checkpoint(
        run_dir: &Path,
        which: Which,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let mut attempts = 0;
        loop {
            let dir = existing_dir(run_dir, which);
            match Self::open(&dir, device) {
                // The version may still be there half-deleted: what shows the save is that the
                // link has moved on.
                Err(_) if existing_dir(run_dir, which) != dir && attempts < REOPEN_ATTEMPTS => {
                    attempts += 1
                }
                opened => return opened,
            }
        }
    }

    /// Loads the bundle in `dir` (a checkpoint directory or an exported bundle) onto `device`,
    /// after checking its manifest.
    pub fn open(dir: &Path, device: &Device) -> Result<Self, TrainError> {
        let manifest = Manifest::verify(dir)?;
        let config = ExperimentConfig::load_resolved(&dir.join(CONFIG_FILE))?;
        let state: TrainerState = read_json(&dir.join(STATE_FILE))?;
        let normalization: Option<Normalization> =
            if manifest.files.contains_key(NORMALIZATION_FILE) {
                Some(read_json(&dir.join(NORMALIZATION_FILE))?)
            } else {
                None
            };
        let section = config.data.section();
        let deployment = section.deployment(&config, normalization.as_ref())?;
        let geometry = match &config.geometry {
            GeometrySection::AffineProxies(proxies) => {
                let path = dir.join(ATLAS_CACHE);
                if !manifest.files.contains_key(ATLAS_CACHE) {
                    return Err(TrainError::Checkpoint {
                        path,
                        message: "affine-proxy geometry, but the manifest lists no atlas".into(),
                    });
                }
                let bytes = std::fs::read(&path).map_err(|e| TrainError::io(&path, e))?;
                let (atlas, _) = AffineProxyAtlas::from_bytes(&bytes, &path)?;
                if atlas.dim() != config.data.state_dim()
                    || atlas.cond_dim() != config.data.cond_dim()
                {
                    return Err(TrainError::Checkpoint {
                        path,
                        message: format!(
                            "atlas of {}-d states and {}-d conditions for a config of {} and {}",
                            atlas.dim(),
                            atlas.cond_dim(),
                            config.data.state_dim(),
                            config.data.cond_dim()
                        ),
                    });
                }
                ExperimentGeometry::Proxies(ProxyGeometry {
                    atlas: Arc::new(atlas),
                    selector: proxies.selector,
                })
            }
            GeometrySection::RotationBlocks(_) => {
                ExperimentGeometry::Rotations(section.rotation_blocks()?)
            }
        };
        let weights = dir.join(&manifest.weights);
        let template = init_network(&config, device, config.experiment.seed)?;
        let network = crate::checkpoint::load_weights(template, &weights)?;
        let host = network.host_copy(device);
        let schedule = ContractionSchedule::new(config.schedule.alpha0, config.schedule.beta)?;
        Ok(Self {
            prior: Prior::of(&config),
            config,
            manifest,
            state,
            geometry,
            schedule,
            deployment,
            normalization,
            network,
            host,
            device: device.clone(),
        })
    }

    /// State dimension `n`.
    pub fn dim(&self) -> usize {
        self.config.data.state_dim()
    }

    /// Condition values per plan (0: unconditioned).
    pub fn cond_dim(&self) -> usize {
        self.config.data.cond_dim()
    }

    /// The solver the method prescribes: MSFM in log time to `1 − δ`, FM uniformly in `t`.
    pub fn solver(&self, steps: usize, rule: StepRule, delta: f64) -> Result<Solver, TrainError> {
        Ok(Solver::new(rule, steps, self.config.experiment.method.time_grid(delta))?)
    }

    /// The config's own sampler (`[sample]`).
    pub fn default_solver(&self) -> Result<Solver, TrainError> {
        let s = &self.config.sample;
        self.solver(s.steps, s.method, s.delta)
    }

    /// Integrates plans from the sources `x0`, each row with its normalised condition;
    /// `observe` sees every solver state.
    pub fn integrate(
        &self,
        x0: Vec<f64>,
        conditions: Option<Vec<f64>>,
        solver: &Solver,
        observe: impl FnMut(usize, f64, &[f64]),
    ) -> Result<Vec<f64>, TrainError> {
        let flow = Flow {
            config: &self.config,
            network: &self.network,
            host: self.host.as_ref(),
            geometry: &self.geometry,
            schedule: self.schedule,
            device: &self.device,
        };
        flow.integrate(x0, conditions, solver, observe)
    }

    /// The closed-loop planner: one plan per row of raw (unnormalised) `conditions` from the
    /// sources `x0`. Returns the plans decoded by the task (Push-T: pixels, clipped to the
    /// workspace; Square: absolute OSC_POSE commands against each row's current grip-site
    /// pose) and each plan's terminal off-manifold error (the off-proxy error, or the
    /// rotation blocks' largest pre-projection deviation).
    pub fn plan(
        &self,
        conditions: &[f64],
        x0: Vec<f64>,
        solver: &Solver,
    ) -> Result<(Vec<Vec<f64>>, Vec<f64>), TrainError> {
        let (n, width) = (self.dim(), self.cond_dim());
        let rows = x0.len() / n;
        if x0.len() != rows * n || conditions.len() != rows * width {
            return Err(TrainError::Config {
                key: "observation".into(),
                value: format!("{} condition values for {rows} plans", conditions.len()),
                reason: format!("this policy plans from {width} condition values per plan"),
            });
        }
        let normalized = (width > 0).then(|| self.deployment.normalize_conditions(conditions));
        let end = self.integrate(x0, normalized.clone(), solver, |_, _, _| {})?;
        let off_manifold = self.geometry.as_dyn().distances(&end, normalized.as_deref())?;
        Ok((self.deployment.decode_observed(&end, conditions)?, off_manifold))
    }
}

/// What [`export_bundle`] wrote.
#[derive(Clone, Debug, Serialize)]
pub struct ExportedBundle {
    /// The bundle directory.
    pub dir: PathBuf,
    /// Its manifest's fingerprint.
    pub fingerprint: String,
    /// The files it holds, with their sizes.
    pub files: BTreeMap<String, u64>,
}

/// Copies the bundle in the checkpoint directory `checkpoint` (only the files its manifest
/// lists, after checking them) to `out`, written under a temporary name and renamed into place.
pub fn export_bundle(checkpoint: &Path, out: &Path) -> Result<ExportedBundle, TrainError> {
    let manifest = Manifest::verify(checkpoint)?;
    if out.exists() {
        return Err(TrainError::Io {
            path: out.to_path_buf(),
            message: "already exists; choose another --out or remove it".into(),
        });
    }
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = out.with_file_name(format!(".{name}.tmp"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
    for file in manifest.files.keys() {
        std::fs::copy(checkpoint.join(file), tmp.join(file))
            .map_err(|e| TrainError::io(checkpoint.join(file), e))?;
    }
    let text = pretty_json(&tmp.join(MANIFEST_FILE), &manifest)?;
    write_atomic(&tmp.join(MANIFEST_FILE), text.as_bytes())?;
    std::fs::rename(&tmp, out).map_err(|e| TrainError::io(out, e))?;
    Ok(ExportedBundle {
        dir: out.to_path_buf(),
        fingerprint: manifest.fingerprint(),
        files: manifest.files.iter().map(|(n, d)| (n.clone(), d.bytes)).collect(),
    })
}
