//! Portable weights: a checkpoint's model (and EMA) as safetensors with PyTorch names and
//! layouts, so other frameworks can load them tensor for tensor.
//!
//! Names are the module paths of shared docs/unet.md (`down.0.0.block1.conv.weight`,
//! `time_mlp.0.weight`, `head.1.bias`); layouts are PyTorch's: conv `[out, in, k]`, transposed
//! conv `[in, out, k]`, linear `[out, in]`, GroupNorm `weight`/`bias`.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use burn::tensor::Device;
use serde::Serialize;

use crate::bundle::Manifest;
use crate::checkpoint::{self, Which};
use crate::config::ExperimentConfig;
use crate::error::TrainError;
use crate::experiment::init_network;
use crate::network::VelocityNet;
use msfm_run::CONFIG_FILE;

/// Burn field names where a PyTorch `Sequential` numbers its children (the activation between
/// the two time-MLP layers takes index 1).
const RENAMES: [(&str, &str); 4] = [
    ("time_mlp.hidden.", "time_mlp.0."),
    ("time_mlp.output.", "time_mlp.2."),
    ("head.block.", "head.0."),
    ("head.out.", "head.1."),
];

fn store_error(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Checkpoint { path: path.to_path_buf(), message: e.to_string() }
}

fn architecture(net: &VelocityNet) -> &'static str {
    match net {
        VelocityNet::Mlp(_) => "mlp",
        VelocityNet::Unet(_) => "temporal_unet",
    }
}

/// Writes `net` to `path` as safetensors (through a temporary file, then a rename).
/// Returns the number of tensors written.
pub fn save_safetensors(
    net: &VelocityNet,
    path: &Path,
    config_toml: &str,
) -> Result<usize, TrainError> {
    let tmp = path.with_extension("safetensors.tmp");
    let mut store = RENAMES
        .iter()
        .fold(SafetensorsStore::from_file(&tmp), |s, (burn, torch)| {
            s.with_key_remapping(format!("^{}", regex_escape(burn)), *torch)
        })
        .with_to_adapter(BurnToPyTorchAdapter)
        .overwrite(true)
        .metadata("msfm.architecture", architecture(net))
        .metadata("msfm.config", config_toml);
    match net {
        VelocityNet::Mlp(m) => m.save_into(&mut store),
        VelocityNet::Unet(u) => u.save_into(&mut store),
    }
    .map_err(|e| store_error(path, e))?;
    std::fs::rename(&tmp, path).map_err(|e| TrainError::io(path, e))?;
    Ok(tensor_count(net))
}

/// Loads safetensors written by [`save_safetensors`] (or by PyTorch with the same names) into
/// `template`. Every tensor of the network must be present with its shape, and nothing else.
pub fn load_safetensors(template: VelocityNet, path: &Path) -> Result<VelocityNet, TrainError> {
    if !path.exists() {
        return Err(store_error(path, "no such file"));
    }
    let mut store = RENAMES
        .iter()
        .fold(SafetensorsStore::from_file(path), |s, (burn, torch)| {
            s.with_key_remapping(format!("^{}", regex_escape(torch)), *burn)
        })
        .with_from_adapter(PyTorchToBurnAdapter);
    let mut net = template;
    let result = match &mut net {
        VelocityNet::Mlp(m) => m.load_from(&mut store),
        VelocityNet::Unet(u) => u.load_from(&mut store),
    }
    .map_err(|e| store_error(path, e))?;
    if !result.errors.is_empty() || !result.missing.is_empty() || !result.unused.is_empty() {
        let missing: Vec<&str> = result.missing.iter().map(|(p, _)| p.as_str()).collect();
        return Err(store_error(
            path,
            format!(
                "does not match the network: missing {missing:?}, unexpected {:?}, errors {:?}",
                result.unused, result.errors
            ),
        ));
    }
    Ok(net)
}

fn regex_escape(literal: &str) -> String {
    literal.replace('.', r"\.")
}

struct CountTensors(usize);

impl burn::module::ModuleVisitor for CountTensors {
    fn visit_float<const D: usize>(&mut self, _: &burn::module::Param<burn::tensor::Tensor<D>>) {
        self.0 += 1;
    }
}

fn tensor_count(net: &VelocityNet) -> usize {
    let mut count = CountTensors(0);
    net.visit(&mut count);
    count.0
}

/// What `msfm export` wrote.
#[derive(Clone, Debug, Serialize)]
pub struct Exported {
    /// The live (or, for `best`, evaluation) weights.
    pub model: PathBuf,
    /// The EMA weights, when the checkpoint keeps them.
    pub ema: Option<PathBuf>,
    /// Tensors per file.
    pub tensors: usize,
    /// Trainable parameters per file.
    pub parameters: usize,
}

/// Exports `which` checkpoint of `run_dir` into `out_dir` as `model.safetensors` (and
/// `ema.safetensors`).
pub fn export_run(
    run_dir: &Path,
    which: Which,
    out_dir: &Path,
    device: &Device,
) -> Result<Exported, TrainError> {
    let dir = checkpoint::existing_dir(run_dir, which);
    Manifest::verify(&dir)?;
    let config = ExperimentConfig::load_resolved(&dir.join(CONFIG_FILE))?;
    let template = init_network(&config, device, config.experiment.seed)?;
    let loaded = checkpoint::load(run_dir, which, template, None)?;
    std::fs::create_dir_all(out_dir).map_err(|e| TrainError::io(out_dir, e))?;
    let toml = config.to_toml()?;
    let model = out_dir.join("model.safetensors");
    let tensors = save_safetensors(&loaded.model, &model, &toml)?;
    let ema = match &loaded.ema {
        Some(ema) => {
            let path = out_dir.join("ema.safetensors");
            save_safetensors(ema, &path, &toml)?;
            Some(path)
        }
        None => None,
    };
    Ok(Exported { model, ema, tensors, parameters: loaded.model.num_params() })
}

#[cfg(test)]
mod tests {
    use burn::module::{ModuleVisitor, Param};
    use burn::tensor::Tensor;
    use msfm_nn::{TemporalUnetConfig, init_seeded};

    use super::*;

    struct Bits(Vec<u32>);

    impl ModuleVisitor for Bits {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let values = param.val().into_data().try_to_vec::<f32>().unwrap();
            self.0.extend(values.iter().map(|v| v.to_bits()));
        }
    }

    fn bits(net: &VelocityNet) -> Vec<u32> {
        let mut b = Bits(Vec::new());
        net.visit(&mut b);
        b.0
    }

    fn unet(seed: u64) -> VelocityNet {
        let config = TemporalUnetConfig::square();
        VelocityNet::Unet(init_seeded(&msfm_testkit::device(), seed, |d| config.init(d)).unwrap())
    }

    #[test]
    fn unet_weights_round_trip_bit_exactly_with_pytorch_names_and_layouts() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        let source = unet(1);
        let tensors = save_safetensors(&source, &path, "").unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len]).unwrap();
        let shape = |name: &str| -> Vec<usize> {
            let entry =
                header.get(name).unwrap_or_else(|| panic!("{name} missing from the export"));
            serde_json::from_value(entry["shape"].clone()).unwrap()
        };
        assert_eq!(shape("time_mlp.0.weight"), [156, 78]);
        assert_eq!(shape("time_mlp.2.bias"), [78]);
        assert_eq!(shape("down.0.0.block1.conv.weight"), [32, 13, 3]);
        assert_eq!(shape("down.0.0.block1.norm.weight"), [32]);
        assert_eq!(shape("down.0.0.film.weight"), [64, 152]);
        assert_eq!(shape("down.0.0.skip.weight"), [32, 13, 1]);
        assert_eq!(shape("upsample.0.weight"), [60, 60, 4]);
        assert_eq!(shape("head.0.norm.bias"), [32]);
        assert_eq!(shape("head.1.weight"), [13, 32, 1]);
        assert_eq!(shape("cond_encoder.weight"), [74, 118]);
        assert_eq!(header["__metadata__"]["msfm.architecture"], "temporal_unet");
        assert_eq!(header.as_object().unwrap().len() - 1, tensors);

        let loaded = load_safetensors(unet(2), &path).unwrap();
        assert_ne!(bits(&unet(2)), bits(&source));
        assert_eq!(bits(&loaded), bits(&source));
    }

    #[test]
    fn a_file_for_another_network_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        let config = TemporalUnetConfig::pusht();
        let pusht =
            VelocityNet::Unet(init_seeded(&msfm_testkit::device(), 0, |d| config.init(d)).unwrap());
        save_safetensors(&pusht, &path, "").unwrap();
        let err = load_safetensors(unet(0), &path).unwrap_err().to_string();
        assert!(err.contains("model.safetensors"), "{err}");
    }
}
