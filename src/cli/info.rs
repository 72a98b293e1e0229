//! `stereoflow info`: its options.

use clap::Args;
use std::path::PathBuf;

use super::dataset::DatasetArgs;

pub const INFO_EXAMPLES: &str = "Examples:
  stereoflow info weights/stereoflow-cpu.safetensors
  stereoflow info out/kitti/training/image_2/000000_10.pfm
  stereoflow info data/kitti2015              # detects the dataset layout
  stereoflow info data/MiddEval3 --dataset middlebury --split Q";

#[derive(Args, Debug)]
pub struct InfoArgs {
    /// A .safetensors file, a disparity map, an image, or a dataset folder.
    pub path: PathBuf,
    #[command(flatten)]
    pub data: DatasetArgs,
}

pub fn run(args: &InfoArgs) -> anyhow::Result<()> {
    if args.data.root.is_some() {
        anyhow::bail!("info takes the dataset folder as its PATH: drop --root");
    }
    let text = crate::info::describe(&args.path, args.data.dataset, &args.data.spec())?;
    crate::io::stdout::print(&text)
}
