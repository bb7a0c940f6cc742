//! `terrasense token create --scope upload,read`: makes an API token, prints it once.

use std::path::PathBuf;

use anyhow::Context;
use terrasense::store::tokens::{create_token, parse_scopes};
use terrasense::store::DataDir;

#[derive(Debug, clap::Args)]
pub struct TokenArgs {
    #[command(subcommand)]
    pub command: TokenCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum TokenCommand {
    /// Creates a token with the given scopes and prints it; only its SHA-256 is stored.
    Create {
        /// Comma-separated scopes: upload, read, admin.
        #[arg(long)]
        scope: String,
        /// Data directory: `terrasense.db` and `blobs/`.
        #[arg(long, default_value = "./data", env = "TERRASENSE_DATA_DIR")]
        data_dir: PathBuf,
    },
}

pub fn run(args: TokenArgs) -> anyhow::Result<()> {
    match args.command {
        TokenCommand::Create { scope, data_dir } => {
            let scopes = parse_scopes(&scope)?;
            anyhow::ensure!(!scopes.is_empty(), "--scope names no scope");
            let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
            let token = runtime.block_on(async {
                let (db, _blobs) = DataDir::new(&data_dir).open().await?;
                create_token(&db, &scopes).await
            })?;
            eprintln!(
                "created token {} with scopes {}; it is shown only this once:",
                token.id, scope
            );
            println!("{}", token.secret);
            Ok(())
        }
    }
}
