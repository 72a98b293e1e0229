//! `stereoflow convert`: its options, and the report of what was stored.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;

use crate::io::stdout::print as stdout;

pub const CONVERT_EXAMPLES: &str = "Examples:
  stereoflow convert stereoflow_s.pth weights/stereoflow-s.safetensors \\
      --config stereoflow-s
  # a DEFOM-Stereo checkpoint fills the shared modules (the rest is missing)
  stereoflow convert defom.pth out.safetensors --config stereoflow-l \\
      --map weights-spec/mappings/defom.toml
  stereoflow convert ckpt.pth weights/s-f16.safetensors --config stereoflow-s \\
      --dtype f16
  # published weights plus the new modules: later checkpoints fill the gaps
  stereoflow convert dav2_vitl.pth defom.pth new_modules.pth sf-l.safetensors \\
      --config stereoflow-l --map weights-spec/mappings/dav2.toml \\
      --map weights-spec/mappings/defom.toml --map -

The checkpoint may be a bare state_dict or nested under \"state_dict\" or \"model\";
DataParallel's \"module.\" prefix is stripped. Every tensor is checked against the
config's manifest (weights-spec/manifests): a missing or wrong-shaped required tensor
is reported and nothing is written. Only inference tensors are stored, with the
config JSON in the file's metadata.";

/// `--dtype` values of `convert`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum StoredDType {
    F32,
    F16,
}

#[derive(Args, Debug)]
pub struct ConvertArgs {
    /// Checkpoints (.pth/.pt, zip format, or .safetensors), then the output .safetensors
    /// file (written atomically). A later checkpoint fills only what earlier ones lack.
    #[arg(value_name = "FILE", num_args = 2.., required = true)]
    pub files: Vec<PathBuf>,
    /// Config name: stereoflow-l, stereoflow-b, stereoflow-s, stereoflow-cpu, stereoflow-tiny,
    /// stereoflow-tiny-vit, stereoflow-tiny-lk.
    #[arg(long, value_name = "NAME")]
    pub config: String,
    /// Rename table (TOML with `drop`, `[exact]`, `[prefix]`), applied after stripping
    /// `module.`: once for every checkpoint, or once per checkpoint in order (`-` = none).
    #[arg(long, value_name = "FILE")]
    pub map: Vec<PathBuf>,
    /// Stored float type.
    #[arg(long, value_enum, default_value_t = StoredDType::F32, value_name = "f32|f16")]
    pub dtype: StoredDType,
}

pub fn run(args: &ConvertArgs, quiet: bool) -> Result<()> {
    let spec = crate::weights::manifest::Spec::shipped(&args.config)?;
    let (output, inputs) = args.files.split_last().context("give CHECKPOINT... OUT")?;
    // The last path is written: a forgotten OUT must not turn a checkpoint into the output.
    if output
        .extension()
        .is_none_or(|e| !e.eq_ignore_ascii_case("safetensors"))
    {
        bail!(
            "{}: the output (the last path) must be a .safetensors file",
            output.display()
        );
    }
    let mut plan = crate::outputs::plan::OutputPlan::new();
    inputs.iter().for_each(|p| plan.input(p));
    plan.output(output)?;
    plan.check()?;
    // Only a file this command wrote may be replaced: anything else there may be a checkpoint.
    if output.exists() {
        let ours = crate::weights::manifest::read_safetensors_header(output).is_ok_and(|h| {
            h.metadata
                .get("format")
                .is_some_and(|f| f == "stereoflow-weights-1")
        });
        if !ours {
            bail!("{}: exists and is not a weights file written by `stereoflow convert`; refusing to replace it (is it a checkpoint meant as an input? the output is the last path)", output.display());
        }
    }
    let read = |p: &PathBuf| -> Result<crate::weights::convert::Mapping> {
        if p.as_os_str() == "-" {
            Ok(Default::default())
        } else {
            crate::weights::convert::Mapping::read(p)
        }
    };
    let mappings: Vec<crate::weights::convert::Mapping> = match args.map.len() {
        0 => vec![Default::default(); inputs.len()],
        1 => vec![read(&args.map[0])?; inputs.len()],
        n if n == inputs.len() => args.map.iter().map(read).collect::<Result<_>>()?,
        n => bail!("{n} --map given for {} checkpoints: give one for all, or one per checkpoint in order (`-` for none)", inputs.len()),
    };
    let sources: Vec<crate::weights::convert::Source> = inputs
        .iter()
        .zip(&mappings)
        .map(|(path, mapping)| crate::weights::convert::Source { path, mapping })
        .collect();
    let dtype = match args.dtype {
        StoredDType::F32 => candle_core::DType::F32,
        StoredDType::F16 => candle_core::DType::F16,
    };
    let done = crate::weights::convert::convert_sources(&sources, output, &spec, dtype)?;
    if !quiet {
        let mut text = format!(
            "{}: {} tensors stored as {} ({:.2} MB), config {}\n{}",
            output.display(),
            done.stored,
            match args.dtype {
                StoredDType::F32 => "f32",
                StoredDType::F16 => "f16",
            },
            done.bytes as f64 / 1e6,
            spec.name,
            done.check.report(20)
        );
        for kept in &done.kept_settings {
            text += &format!("kept from the source's stored config: {kept}\n");
        }
        if sources.len() > 1 {
            text += &done.provenance_report();
        } else if done.dropped_by_map > 0 {
            text += &format!("{} tensors dropped by the mapping\n", done.dropped_by_map);
        }
        stdout(&text)?;
    }
    Ok(())
}
