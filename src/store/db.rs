//! The metadata database: SQLite (the embedded default, one file in the data directory) or
//! PostgreSQL (`postgres://`, for several hosts). One store API over both through sqlx's `Any`
//! driver: every query is written once, with `$N` parameters (both engines read them), and the
//! few that differ between the dialects branch on [`Backend`]. Each backend has its own
//! migrations (`migrations/sqlite`, `migrations/postgres`), applied at start.

use std::path::Path;
use std::time::Duration;

use sqlx::any::{AnyConnectOptions, AnyPoolOptions};
use sqlx::{Any, AnyPool, Executor, Transaction};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database error: {0}")]
    Sqlx(#[from] sqlx::Error),
    #[error("migration error: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("blob store I/O error at {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("stored data is inconsistent: {0}")]
    Corrupt(String),
    #[error("{0} is not supported on the {1} backend")]
    Unsupported(&'static str, Backend),
    #[error(
        "the data directory {dir} holds the files of a {recorded} store, not {asked}: open it \
         with the --database (TERRASENSE_DATABASE) it was used with, none for its own SQLite \
         file"
    )]
    WrongBackend {
        dir: String,
        recorded: String,
        asked: &'static str,
    },
}

/// Which engine holds the metadata.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

impl Backend {
    /// The backend's name in files (a data directory's `backend` marker).
    pub fn key(self) -> &'static str {
        match self {
            Self::Sqlite => "sqlite",
            Self::Postgres => "postgres",
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Sqlite => "SQLite",
            Self::Postgres => "PostgreSQL",
        })
    }
}

/// Where the metadata lives: a SQLite file or a PostgreSQL server.
#[derive(Clone, PartialEq, Eq)]
pub enum DatabaseUrl {
    Sqlite(std::path::PathBuf),
    Postgres(String),
}

impl DatabaseUrl {
    /// `postgres://…` or `postgresql://…` is a server; `sqlite://PATH` or a bare path a file.
    pub fn parse(text: &str) -> Result<Self, String> {
        if text.starts_with("postgres://") || text.starts_with("postgresql://") {
            return Ok(Self::Postgres(text.to_string()));
        }
        if let Some(path) = text.strip_prefix("sqlite://") {
            return Ok(Self::Sqlite(path.into()));
        }
        if text.contains("://") {
            return Err(format!(
                "unsupported database URL {text:?}: expected postgres://… or a SQLite file path"
            ));
        }
        Ok(Self::Sqlite(text.into()))
    }

    pub fn backend(&self) -> Backend {
        match self {
            Self::Sqlite(_) => Backend::Sqlite,
            Self::Postgres(_) => Backend::Postgres,
        }
    }
}

/// The URL without its password, for logs and errors.
impl std::fmt::Debug for DatabaseUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Sqlite(path) => write!(f, "sqlite://{}", path.display()),
            Self::Postgres(url) => match url::Url::parse(url) {
                Ok(mut parsed) if parsed.password().is_some() => {
                    let _ = parsed.set_password(Some("***"));
                    write!(f, "{parsed}")
                }
                _ => f.write_str(url),
            },
        }
    }
}

/// The database handles. On SQLite, writes go through the single `writer` connection, which
/// removes most SQLITE_BUSY errors between this process's tasks (other processes wait on the
/// busy timeout); on PostgreSQL both are the same pool.
#[derive(Clone, Debug)]
pub struct Db {
    pub writer: AnyPool,
    pub reader: AnyPool,
    backend: Backend,
    /// The server's URL on PostgreSQL, for connections `Any` has no API for (`LISTEN`).
    postgres_url: Option<String>,
}

pub static SQLITE_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/sqlite");
pub static POSTGRES_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/postgres");

/// The key of the transaction-level advisory lock that serialises PostgreSQL's write
/// transactions as SQLite's write lock does ("terrasen" in ASCII).
const WRITE_LOCK_KEY: i64 = 0x7465_7272_6173_656e;

/// Connections to a PostgreSQL server per process: API handlers and workers share them.
const POSTGRES_POOL_SIZE: u32 = 16;

impl Db {
    /// Opens (creating if needed) a SQLite database file and applies pending migrations.
    pub async fn open(path: &Path) -> Result<Self, StoreError> {
        Self::connect(&DatabaseUrl::Sqlite(path.to_path_buf())).await
    }

    /// Connects to the database and applies pending migrations.
    pub async fn connect(url: &DatabaseUrl) -> Result<Self, StoreError> {
        sqlx::any::install_default_drivers();
        match url {
            DatabaseUrl::Sqlite(path) => Self::open_sqlite(path).await,
            DatabaseUrl::Postgres(url) => Self::connect_postgres(url).await,
        }
    }

    async fn open_sqlite(path: &Path) -> Result<Self, StoreError> {
        let url = |mode: &str| format!("sqlite://{}?mode={mode}", path.display());
        let writer = AnyPoolOptions::new()
            .max_connections(1)
            .after_connect(|conn, _| {
                Box::pin(async move {
                    conn.execute(sqlite_pragmas(true)).await?;
                    Ok(())
                })
            })
            .connect_with(url("rwc").parse::<AnyConnectOptions>()?)
            .await?;
        SQLITE_MIGRATOR.run(&writer).await?;
        let reader = AnyPoolOptions::new()
            .max_connections(8)
            .after_connect(|conn, _| {
                Box::pin(async move {
                    conn.execute(sqlite_pragmas(false)).await?;
                    Ok(())
                })
            })
            .connect_with(url("ro").parse::<AnyConnectOptions>()?)
            .await?;
        Ok(Self {
            writer,
            reader,
            backend: Backend::Sqlite,
            postgres_url: None,
        })
    }

    async fn connect_postgres(url: &str) -> Result<Self, StoreError> {
        let pool = AnyPoolOptions::new()
            .max_connections(POSTGRES_POOL_SIZE)
            .acquire_timeout(Duration::from_secs(30))
            .connect(url)
            .await?;
        // The migrator takes an advisory lock: processes starting together migrate once.
        POSTGRES_MIGRATOR.run(&pool).await?;
        Ok(Self {
            writer: pool.clone(),
            reader: pool,
            backend: Backend::Postgres,
            postgres_url: Some(url.to_string()),
        })
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// The PostgreSQL server's URL; `None` on SQLite.
    pub fn postgres_url(&self) -> Option<&str> {
        self.postgres_url.as_deref()
    }

    /// A write transaction that no other writer interleaves with: `BEGIN IMMEDIATE` on SQLite
    /// (a deferred transaction that reads and then writes fails with SQLITE_BUSY instead of
    /// waiting for the lock), a transaction holding the store's advisory lock on PostgreSQL,
    /// so that every read-then-write keeps the rules it was written under.
    pub async fn begin_write(&self) -> Result<Transaction<'static, Any>, StoreError> {
        let mut tx = self.begin_row_locking().await?;
        self.lock_writers(&mut tx).await?;
        Ok(tx)
    }

    /// A write transaction that relies on row locks only: on PostgreSQL it does not wait for
    /// other writers (the queue's claim, with `FOR UPDATE SKIP LOCKED`); on SQLite it is
    /// [`Db::begin_write`]'s, there being one writer anyway.
    pub async fn begin_row_locking(&self) -> Result<Transaction<'static, Any>, StoreError> {
        Ok(match self.backend {
            Backend::Sqlite => self.writer.begin_with("BEGIN IMMEDIATE").await?,
            Backend::Postgres => self.writer.begin().await?,
        })
    }

    /// Takes the writers' lock if it is free; whether this transaction holds it (always on
    /// SQLite).
    pub async fn try_lock_writers(
        &self,
        tx: &mut Transaction<'static, Any>,
    ) -> Result<bool, StoreError> {
        Ok(match self.backend {
            Backend::Sqlite => true,
            Backend::Postgres => {
                let (locked,): (bool,) = sqlx::query_as("SELECT pg_try_advisory_xact_lock($1)")
                    .bind(WRITE_LOCK_KEY)
                    .fetch_one(&mut **tx)
                    .await?;
                locked
            }
        })
    }

    /// Takes the writers' lock inside a transaction begun with [`Db::begin_row_locking`]
    /// (a no-op on SQLite, whose transaction holds the write lock already).
    pub async fn lock_writers(&self, tx: &mut Transaction<'static, Any>) -> Result<(), StoreError> {
        if self.backend == Backend::Postgres {
            sqlx::query("SELECT pg_advisory_xact_lock($1)")
                .bind(WRITE_LOCK_KEY)
                .execute(&mut **tx)
                .await?;
        }
        Ok(())
    }
}

/// Set on every SQLite connection; the writer's also choose the journal (WAL: readers never
/// wait for the writer) and its durability.
fn sqlite_pragmas(writer: bool) -> &'static str {
    const READER: &str = "PRAGMA foreign_keys = ON; PRAGMA busy_timeout = 10000;";
    const WRITER: &str = "PRAGMA foreign_keys = ON; PRAGMA busy_timeout = 10000; \
                          PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL;";
    if writer {
        WRITER
    } else {
        READER
    }
}

/// A 0/1 integer column read as a `bool` (both schemas keep flags as integers, which
/// `Any` does not decode into `bool`): `#[sqlx(try_from = "IntFlag")]`.
pub struct IntFlag(i64);

impl sqlx::Type<Any> for IntFlag {
    fn type_info() -> sqlx::any::AnyTypeInfo {
        <i64 as sqlx::Type<Any>>::type_info()
    }

    fn compatible(ty: &sqlx::any::AnyTypeInfo) -> bool {
        <i64 as sqlx::Type<Any>>::compatible(ty)
    }
}

impl<'r> sqlx::Decode<'r, Any> for IntFlag {
    fn decode(value: sqlx::any::AnyValueRef<'r>) -> Result<Self, sqlx::error::BoxDynError> {
        Ok(Self(<i64 as sqlx::Decode<Any>>::decode(value)?))
    }
}

impl From<IntFlag> for bool {
    fn from(flag: IntFlag) -> bool {
        flag.0 != 0
    }
}

/// The schema's text timestamps (`2026-12-25T05:55:01.123Z`: UTC, milliseconds), which sort
/// as they compare; `offset` from now.
pub fn utc_timestamp(offset: time::Duration) -> String {
    let format = time::macros::format_description!(
        "[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z"
    );
    (time::OffsetDateTime::now_utc() + offset)
        .format(&format)
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn database_urls_name_their_backend_and_hide_passwords() {
        let pg = DatabaseUrl::parse("postgres://u:secret@db:5432/ts").unwrap();
        assert_eq!(pg.backend(), Backend::Postgres);
        assert!(!format!("{pg:?}").contains("secret"));
        assert_eq!(
            DatabaseUrl::parse("sqlite:///var/ts.db").unwrap(),
            DatabaseUrl::Sqlite("/var/ts.db".into())
        );
        assert_eq!(
            DatabaseUrl::parse("data/ts.db").unwrap().backend(),
            Backend::Sqlite
        );
        assert!(DatabaseUrl::parse("mysql://x/y")
            .unwrap_err()
            .contains("mysql://x/y"));
    }

    #[test]
    fn timestamps_have_the_schemas_shape() {
        let now = utc_timestamp(time::Duration::ZERO);
        assert_eq!(now.len(), "2026-12-25T05:55:01.123Z".len(), "{now}");
        assert!(now.ends_with('Z') && now.as_bytes()[10] == b'T');
        assert!(utc_timestamp(time::Duration::days(1)) > now);
    }
}
