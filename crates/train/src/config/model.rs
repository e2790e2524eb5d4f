//! `[model]`: the MLP, and the U-Net section translated into `TemporalUnetConfig` (a preset,
//! or every field `TemporalUnetConfig::new` takes, with any other field overridden by name).

use msfm_nn::{NnError, TemporalUnetConfig};
use serde::{Deserialize, Serialize};

use super::{Activation, invalid};
use crate::error::TrainError;

/// `[model]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ModelSection {
    /// A multilayer perceptron on `[x, t, c]`.
    Mlp(MlpSection),
    /// The temporal conditional U-Net (shared docs/unet.md).
    Unet(UnetSection),
}

/// `[model] kind = "mlp"`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MlpSection {
    /// Hidden widths.
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
}

/// The paper's U-Net presets.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum UnetPreset {
    /// 2 × 8, widths 16/32/64, k5, 8 groups, ELU, d = 32, raw 6-dim condition.
    Pusht,
    /// 13 × 64, widths 32/60/124, k3, 4 groups, SiLU, d = 78, 118 → 74 condition encoder.
    Square,
}

impl UnetPreset {
    fn config(self) -> TemporalUnetConfig {
        match self {
            Self::Pusht => TemporalUnetConfig::pusht(),
            Self::Square => TemporalUnetConfig::square(),
        }
    }
}

/// `[model] kind = "unet"`: starts from `preset` (or from nothing, then every required field
/// of `TemporalUnetConfig` must be given) and any `TemporalUnetConfig` field given here
/// overrides it. `channels` sets both the input and output channels; `cond_embed = 0` feeds the
/// raw condition to FiLM; `cond_dim` always follows the data.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct UnetSection {
    /// The preset to start from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<UnetPreset>,
    /// Channels per sequence step (the state is `horizon × channels`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub channels: Option<usize>,
    /// Fields of `TemporalUnetConfig` by name.
    #[serde(flatten)]
    pub fields: toml::Table,
}

/// The `TemporalUnetConfig` fields `TemporalUnetConfig::new` takes, which a preset-less section
/// must give (`channels` stands for the two channel counts; `cond_dim` follows the data).
const UNET_REQUIRED: [&str; 9] = [
    "horizon",
    "widths",
    "kernel",
    "groups",
    "activation",
    "blocks_per_level",
    "mid_blocks",
    "time_dim",
    "time_hidden",
];

impl ModelSection {
    /// The same network with every field spelled out and no preset, so a checkpoint's config
    /// builds its network without today's presets.
    pub fn expanded(&self, state_dim: usize, cond_dim: usize) -> Result<Self, TrainError> {
        let Self::Unet(unet) = self else { return Ok(self.clone()) };
        let config = unet.unet_config(state_dim, cond_dim)?;
        let mut fields = toml::Table::try_from(&config)
            .map_err(|e| invalid("model", "", &format!("cannot expand the U-Net config: {e}")))?;
        for key in ["input_channels", "output_channels", "cond_dim"] {
            fields.remove(key);
        }
        Ok(Self::Unet(UnetSection { preset: None, channels: Some(config.input_channels), fields }))
    }
}

impl UnetSection {
    /// The U-Net this section describes for a `state_dim`-dimensional state and a
    /// `cond_dim`-dimensional raw condition; errors name the `model.*` key.
    pub fn unet_config(
        &self,
        state_dim: usize,
        cond_dim: usize,
    ) -> Result<TemporalUnetConfig, TrainError> {
        let to_table = |config: &TemporalUnetConfig| {
            toml::Table::try_from(config)
                .map_err(|e| invalid("model", "", &format!("cannot expand the U-Net config: {e}")))
        };
        // Every field name, with the optional ones filled, and the defaults of `new`.
        let known = to_table(&TemporalUnetConfig::square())?;
        let mut table = match self.preset {
            Some(preset) => to_table(&preset.config())?,
            None => {
                let given = |key: &str| {
                    if key == "channels" {
                        self.channels.is_some()
                    } else {
                        self.fields.contains_key(key)
                    }
                };
                if let Some(key) =
                    std::iter::once("channels").chain(UNET_REQUIRED).find(|k| !given(k))
                {
                    return Err(invalid(
                        &format!("model.{key}"),
                        "(absent)",
                        "required without model.preset",
                    ));
                }
                let mut base = to_table(&TemporalUnetConfig::new(
                    0,
                    0,
                    0,
                    Vec::new(),
                    0,
                    0,
                    Activation::Tanh,
                    0,
                    0,
                    0,
                    0,
                    0,
                ))?;
                base.retain(|k, _| !UNET_REQUIRED.contains(&AsRef::<str>::as_ref(k)));
                base
            }
        };
        for (key, value) in &self.fields {
            if !known.contains_key(key)
                || matches!(key.as_str(), "input_channels" | "output_channels" | "cond_dim")
            {
                return Err(invalid(
                    &format!("model.{key}"),
                    value,
                    "not a U-Net field (see TemporalUnetConfig; use channels for both channel counts)",
                ));
            }
            table.insert(key.clone(), value.clone());
        }
        if let Some(c) = self.channels {
            table.insert("input_channels".into(), toml::Value::Integer(c as i64));
            table.insert("output_channels".into(), toml::Value::Integer(c as i64));
        }
        if table.get("cond_embed").and_then(toml::Value::as_integer) == Some(0) || cond_dim == 0 {
            table.remove("cond_embed");
        }
        table.insert("cond_dim".into(), toml::Value::Integer(cond_dim as i64));
        let config: TemporalUnetConfig =
            table.try_into().map_err(|e: toml::de::Error| invalid("model", "", e.message()))?;
        if config.input_channels * config.horizon != state_dim {
            return Err(invalid(
                "model.horizon",
                config.horizon,
                &format!(
                    "horizon × channels = {} × {} must equal the state dimension {state_dim}",
                    config.horizon, config.input_channels
                ),
            ));
        }
        config.validate().map_err(|e| match e {
            NnError::Invalid { field, value, reason } => {
                let key = match field {
                    "input_channels" | "output_channels" => "channels",
                    other => other,
                };
                TrainError::Config { key: format!("model.{key}"), value, reason }
            }
            other => TrainError::Config {
                key: "model".into(),
                value: String::new(),
                reason: other.to_string(),
            },
        })?;
        Ok(config)
    }
}
