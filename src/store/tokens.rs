//! API bearer tokens and their scopes. A token is 32 random bytes shown once; the database
//! keeps only its SHA-256, so a leaked database does not leak usable tokens.

use std::fmt;
use std::str::FromStr;

use rand::RngCore;
use sha2::{Digest, Sha256};

use super::db::{utc_timestamp, Db, StoreError};

/// What a token may do. Scopes are independent: `admin` does not imply `read` or `upload`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Scope {
    /// `POST /v1/recordings`.
    Upload,
    /// Every `GET` under `/v1`.
    Read,
    /// Datasets, jobs and deletes.
    Admin,
}

impl Scope {
    pub const ALL: [Scope; 3] = [Scope::Upload, Scope::Read, Scope::Admin];

    pub fn as_str(self) -> &'static str {
        match self {
            Scope::Upload => "upload",
            Scope::Read => "read",
            Scope::Admin => "admin",
        }
    }
}

impl fmt::Display for Scope {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown scope {0:?}; expected upload, read or admin")]
pub struct UnknownScope(pub String);

impl FromStr for Scope {
    type Err = UnknownScope;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "upload" => Ok(Scope::Upload),
            "read" => Ok(Scope::Read),
            "admin" => Ok(Scope::Admin),
            other => Err(UnknownScope(other.to_string())),
        }
    }
}

/// Parses `upload,read` into scopes; duplicates are dropped.
pub fn parse_scopes(list: &str) -> Result<Vec<Scope>, UnknownScope> {
    let mut scopes = Vec::new();
    for part in list.split(',').filter(|p| !p.trim().is_empty()) {
        let scope: Scope = part.parse()?;
        if !scopes.contains(&scope) {
            scopes.push(scope);
        }
    }
    Ok(scopes)
}

fn join_scopes(scopes: &[Scope]) -> String {
    scopes
        .iter()
        .map(|s| s.as_str())
        .collect::<Vec<_>>()
        .join(",")
}

/// The SHA-256 of a token, hex encoded: what the database stores and looks up.
pub fn token_sha256(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

/// A newly created token: `secret` is shown to the user once and never stored.
#[derive(Debug, Clone)]
pub struct NewToken {
    pub id: String,
    pub secret: String,
    pub scopes: Vec<Scope>,
    /// RFC 3339 UTC; `None` never expires.
    pub expires_at: Option<String>,
}

/// A stored token as listed: never its secret or hash.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TokenInfo {
    pub id: String,
    pub scopes: Vec<String>,
    pub created_at: String,
    pub expires_at: Option<String>,
    pub revoked_at: Option<String>,
}

/// The longest lifetime `expires_in_days` may ask for (100 years).
pub const MAX_EXPIRES_IN_DAYS: u32 = 36_500;

/// Creates a token with the given scopes that never expires.
pub async fn create_token(db: &Db, scopes: &[Scope]) -> Result<NewToken, StoreError> {
    create_token_expiring(db, scopes, None).await
}

/// Creates a token with the given scopes, expiring `expires_in_days` days from now (1 to
/// [`MAX_EXPIRES_IN_DAYS`]; callers check the range) or never.
pub async fn create_token_expiring(
    db: &Db,
    scopes: &[Scope],
    expires_in_days: Option<u32>,
) -> Result<NewToken, StoreError> {
    let mut bytes = [0u8; 32];
    rand::rng().fill_bytes(&mut bytes);
    let secret = format!("ts_{}", hex::encode(bytes));
    let id = uuid::Uuid::new_v4().to_string();
    let mut tx = db.begin_write().await?;
    let (expires_at,): (Option<String>,) = sqlx::query_as(
        "INSERT INTO tokens (id, token_sha256, scopes, expires_at) VALUES ($1, $2, $3, $4) \
         RETURNING expires_at",
    )
    .bind(&id)
    .bind(token_sha256(&secret))
    .bind(join_scopes(scopes))
    .bind(expires_in_days.map(|days| utc_timestamp(time::Duration::days(i64::from(days)))))
    .fetch_one(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(NewToken {
        id,
        secret,
        scopes: scopes.to_vec(),
        expires_at,
    })
}

/// A `tokens` row as listed: the scopes still comma-separated.
#[derive(sqlx::FromRow)]
struct TokenRow {
    id: String,
    scopes: String,
    created_at: String,
    expires_at: Option<String>,
    revoked_at: Option<String>,
}

/// Every token, oldest first.
pub async fn list_tokens(db: &Db) -> Result<Vec<TokenInfo>, StoreError> {
    let rows: Vec<TokenRow> = sqlx::query_as(
        "SELECT id, scopes, created_at, expires_at, revoked_at FROM tokens \
         ORDER BY created_at, id",
    )
    .fetch_all(&db.reader)
    .await?;
    Ok(rows
        .into_iter()
        .map(|row| TokenInfo {
            id: row.id,
            scopes: row
                .scopes
                .split(',')
                .filter(|s| !s.is_empty())
                .map(str::to_string)
                .collect(),
            created_at: row.created_at,
            expires_at: row.expires_at,
            revoked_at: row.revoked_at,
        })
        .collect())
}

/// Revokes a token; `false` when no token has that id. Revoking twice keeps the first time.
pub async fn revoke_token(db: &Db, id: &str) -> Result<bool, StoreError> {
    let mut tx = db.begin_write().await?;
    let done = sqlx::query(
        "UPDATE tokens SET revoked_at = COALESCE(revoked_at, \
         $2) WHERE id = $1",
    )
    .bind(id)
    .bind(utc_timestamp(time::Duration::ZERO))
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(done.rows_affected() > 0)
}

/// The scopes of a live token: `None` when no such token exists, or it is revoked or expired.
pub async fn lookup_token(db: &Db, token: &str) -> Result<Option<Vec<Scope>>, StoreError> {
    let row: Option<(String,)> = sqlx::query_as(
        "SELECT scopes FROM tokens WHERE token_sha256 = $1 AND revoked_at IS NULL \
         AND (expires_at IS NULL OR expires_at > $2)",
    )
    .bind(token_sha256(token))
    .bind(utc_timestamp(time::Duration::ZERO))
    .fetch_optional(&db.reader)
    .await?;
    match row {
        None => Ok(None),
        Some((scopes,)) => parse_scopes(&scopes)
            .map(Some)
            .map_err(|e| StoreError::Corrupt(format!("tokens.scopes: {e}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scopes_parse_and_reject_unknown_names() {
        assert_eq!(
            parse_scopes("upload, read,upload").unwrap(),
            vec![Scope::Upload, Scope::Read]
        );
        assert_eq!(
            parse_scopes("read,write").unwrap_err(),
            UnknownScope("write".into())
        );
    }
}
