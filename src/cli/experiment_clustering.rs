//! `terrasense experiment clustering` (being built).

#[derive(Debug, clap::Args)]
pub struct ClusteringArgs {
    /// Work folder for the simulated drives and intermediate files.
    #[arg(long, default_value = "target/experiments")]
    pub work_dir: std::path::PathBuf,
}

pub fn run(_args: ClusteringArgs) -> anyhow::Result<()> {
    anyhow::bail!("experiment clustering is not built yet")
}
