//! `terrasense token create --scope upload,read [--expires-in DAYS]`: makes an API token and
//! prints it once; `token list` shows the tokens (never their secrets); `token revoke ID`.

use std::path::PathBuf;

use anyhow::Context;
use terrasense::store::tokens::{
    create_token_expiring, list_tokens, parse_scopes, revoke_token, MAX_EXPIRES_IN_DAYS,
};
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
        /// Days until the token stops working (default: never).
        #[arg(long, value_name = "DAYS")]
        expires_in: Option<u32>,
        #[command(flatten)]
        data: DataDirArg,
    },
    /// Lists the tokens: id, scopes, created, expires, revoked.
    List {
        #[command(flatten)]
        data: DataDirArg,
    },
    /// Revokes a token by id: it is refused (401) from the next request on.
    Revoke {
        id: String,
        #[command(flatten)]
        data: DataDirArg,
    },
}

#[derive(Debug, clap::Args)]
pub struct DataDirArg {
    /// Data directory: `terrasense.db` and `blobs/`.
    #[arg(long, default_value = "./data", env = "TERRASENSE_DATA_DIR")]
    data_dir: PathBuf,
    #[command(flatten)]
    database: super::DatabaseArg,
}

pub fn run(args: TokenArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let open = |data: &DataDirArg| {
        let dir = data.data_dir.clone();
        let database = data.database.database.clone();
        async move { anyhow::Ok(DataDir::new(&dir).open_with(database.as_ref()).await?.0) }
    };
    match args.command {
        TokenCommand::Create {
            scope,
            expires_in,
            data,
        } => {
            let scopes = parse_scopes(&scope)?;
            anyhow::ensure!(!scopes.is_empty(), "--scope names no scope");
            if let Some(days) = expires_in {
                anyhow::ensure!(
                    (1..=MAX_EXPIRES_IN_DAYS).contains(&days),
                    "--expires-in must be in [1, {MAX_EXPIRES_IN_DAYS}] days, not {days}"
                );
            }
            let token = runtime.block_on(async {
                create_token_expiring(&open(&data).await?, &scopes, expires_in)
                    .await
                    .map_err(anyhow::Error::from)
            })?;
            let expires = token
                .expires_at
                .map_or("it never expires".to_string(), |t| {
                    format!("it expires {t}")
                });
            eprintln!(
                "created token {} with scopes {scope}; {expires}; it is shown only this once:",
                token.id
            );
            println!("{}", token.secret);
        }
        TokenCommand::List { data } => {
            let tokens = runtime.block_on(async {
                list_tokens(&open(&data).await?)
                    .await
                    .map_err(anyhow::Error::from)
            })?;
            println!(
                "{:<36}  {:<19}  {:<24}  {:<24}  revoked",
                "id", "scopes", "created", "expires"
            );
            for t in tokens {
                println!(
                    "{:<36}  {:<19}  {:<24}  {:<24}  {}",
                    t.id,
                    t.scopes.join(","),
                    t.created_at,
                    t.expires_at.as_deref().unwrap_or("never"),
                    t.revoked_at.as_deref().unwrap_or("-")
                );
            }
        }
        TokenCommand::Revoke { id, data } => {
            let found = runtime.block_on(async {
                revoke_token(&open(&data).await?, &id)
                    .await
                    .map_err(anyhow::Error::from)
            })?;
            anyhow::ensure!(found, "no token {id}");
            eprintln!("revoked token {id}");
        }
    }
    Ok(())
}
