//! API bearer tokens and their scopes. A token is 32 random bytes shown once; the database
//! keeps only its SHA-256, so a leaked database does not leak usable tokens.

use std::fmt;
use std::str::FromStr;

use rand::RngCore;
use sha2::{Digest, Sha256};

use super::db::{Db, StoreError};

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
}

/// Creates a token with the given scopes.
pub async fn create_token(db: &Db, scopes: &[Scope]) -> Result<NewToken, StoreError> {
    let mut bytes = [0u8; 32];
    rand::rng().fill_bytes(&mut bytes);
    let secret = format!("ts_{}", hex::encode(bytes));
    let id = uuid::Uuid::new_v4().to_string();
    let mut tx = db.begin_write().await?;
    sqlx::query("INSERT INTO tokens (id, token_sha256, scopes) VALUES (?, ?, ?)")
        .bind(&id)
        .bind(token_sha256(&secret))
        .bind(join_scopes(scopes))
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(NewToken {
        id,
        secret,
        scopes: scopes.to_vec(),
    })
}

/// The scopes of a token, or `None` when no such token exists.
pub async fn lookup_token(db: &Db, token: &str) -> Result<Option<Vec<Scope>>, StoreError> {
    let row: Option<(String,)> = sqlx::query_as("SELECT scopes FROM tokens WHERE token_sha256 = ?")
        .bind(token_sha256(token))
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
