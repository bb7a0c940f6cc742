//! `terrasense experiment segmentation` (being built).

#[derive(Debug, clap::Args)]
pub struct SegmentationArgs {
    /// Work folder for the simulated drives and intermediate files.
    #[arg(long, default_value = "target/experiments")]
    pub work_dir: std::path::PathBuf,
}

pub fn run(_args: SegmentationArgs) -> anyhow::Result<()> {
    anyhow::bail!("experiment segmentation is not built yet")
}
