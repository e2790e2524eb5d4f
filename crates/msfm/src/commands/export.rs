//! `msfm export`: a checkpoint's weights as safetensors, or a self-contained bundle.

use anyhow::Result;
use msfm_train::{Which, existing_dir, export_bundle, export_run};

use crate::cli::{ExportArgs, WeightFormat};
use crate::{device, emit};

pub(crate) fn run(args: ExportArgs) -> Result<()> {
    let which = Which::from(args.checkpoint);
    let exported = match args.format {
        WeightFormat::Safetensors => {
            let out = args.out.unwrap_or_else(|| args.run.join("export").join(which.name()));
            serde_json::to_value(export_run(&args.run, which, &out, &device(None)?)?)?
        }
        WeightFormat::Bundle => {
            let out = args.out.unwrap_or_else(|| {
                args.run.join("export").join(format!("{}-bundle", which.name()))
            });
            serde_json::to_value(export_bundle(&existing_dir(&args.run, which), &out)?)?
        }
    };
    emit(serde_json::to_string_pretty(&exported)?)
}
