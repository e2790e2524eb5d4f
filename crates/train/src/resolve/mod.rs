//! A config resolved from its file: the TOML read, `--set` overrides applied to its table
//! before it is typed, every value checked ([`validate`]), and resolved configs saved by older
//! writers read. It sits above the config's schema and the tasks, whose sections check their
//! own keys.

mod validate;

use std::path::Path;

use crate::config::{ExperimentConfig, invalid};
use crate::error::TrainError;

impl ExperimentConfig {
    /// Reads `path`, applies `overrides` (`key.path=value`, the value in TOML syntax or a bare
    /// string) and validates the result.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, TrainError> {
        let mut table = read_table(path)?;
        for item in overrides {
            apply_override(&mut table, item)?;
        }
        Self::from_table(path, table)
    }

    /// Reads the resolved config a run saved (`<run>/config.toml` or a checkpoint's). Runs made
    /// before the sections were split by kind saved every kind's keys; when the file does not
    /// load as it is, the keys that writer added for the other kinds are dropped and it is read
    /// again (the first error stands if that does not help).
    pub fn load_resolved(path: &Path) -> Result<Self, TrainError> {
        Self::load(path, &[]).or_else(|first| {
            let mut table = read_table(path)?;
            if drop_legacy_keys(&mut table) {
                Self::from_table(path, table).map_err(|_| first)
            } else {
                Err(first)
            }
        })
    }

    fn from_table(path: &Path, mut table: toml::Table) -> Result<Self, TrainError> {
        if let Some(geometry) = table.get_mut("geometry").and_then(toml::Value::as_table_mut) {
            geometry.entry("kind").or_insert_with(|| "affine_proxies".into());
        }
        let config: Self = table.try_into().map_err(|e: toml::de::Error| TrainError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }
}

fn read_table(path: &Path) -> Result<toml::Table, TrainError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| TrainError::Io { path: path.to_path_buf(), message: e.to_string() })?;
    toml::from_str(&text)
        .map_err(|e| TrainError::Parse { path: path.to_path_buf(), message: e.to_string() })
}

/// The keys the resolved-config writer before the per-kind sections saved for the other kinds:
/// `(section, kind, keys)`.
const LEGACY_KEYS: [(&str, &str, &[&str]); 6] = [
    (
        "data",
        "ellipse",
        &[
            "root",
            "horizon",
            "split",
            "split_file",
            "val_episodes",
            "test_episodes",
            "split_seed",
            "path",
            "obs_keys",
            "sigma_p",
            "train_mask",
            "val_mask",
        ],
    ),
    (
        "data",
        "pusht",
        &["count", "phi_start", "phi_end", "path", "obs_keys", "sigma_p", "train_mask", "val_mask"],
    ),
    (
        "data",
        "square",
        &[
            "count",
            "phi_start",
            "phi_end",
            "split",
            "split_file",
            "val_episodes",
            "test_episodes",
            "split_seed",
        ],
    ),
    ("prior", "uniform", &["std"]),
    ("prior", "gaussian", &["low", "high"]),
    ("geometry", "rotation_blocks", &["neighbours", "rank", "energy", "selector", "action_weight"]),
];

/// Drops [`LEGACY_KEYS`] from their sections; whether anything was dropped.
fn drop_legacy_keys(table: &mut toml::Table) -> bool {
    let mut dropped = false;
    for (section, kind, keys) in LEGACY_KEYS {
        let Some(entry) = table.get_mut(section).and_then(toml::Value::as_table_mut) else {
            continue;
        };
        if entry.get("kind").and_then(toml::Value::as_str) == Some(kind) {
            for key in keys {
                dropped |= entry.remove(*key).is_some();
            }
        }
    }
    dropped
}

/// Sets `a.b.c = value` in a TOML table, creating tables on the way.
fn apply_override(table: &mut toml::Table, item: &str) -> Result<(), TrainError> {
    let (key, raw) =
        item.split_once('=').ok_or_else(|| invalid("--set", item, "expected key.path=value"))?;
    let key = key.trim();
    let value: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.trim().to_string()),
    };
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(invalid("--set", item, "empty key segment"));
    }
    let mut node = table;
    for part in &parts[..parts.len() - 1] {
        let entry =
            node.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        node = entry
            .as_table_mut()
            .ok_or_else(|| invalid(key, raw, "a parent of this key is not a table"))?;
    }
    node.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}
