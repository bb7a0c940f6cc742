//! Rows for stage outputs kept as folders under the data directory (`artifacts/<stage>/
//! <recording>/<params key>/`); the folder holds the data, the row makes it findable and is
//! removed with its recording.

use super::db::{Db, StoreError};

#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct ArtifactRow {
    pub recording_id: String,
    pub stage: String,
    pub params_key: String,
    pub params_json: String,
    pub path: String,
    pub summary_json: String,
    pub created_at: String,
}

pub async fn get(
    db: &Db,
    recording_id: &str,
    stage: &str,
    params_key: &str,
) -> Result<Option<ArtifactRow>, StoreError> {
    Ok(sqlx::query_as::<_, ArtifactRow>(
        "SELECT * FROM artifacts WHERE recording_id = $1 AND stage = $2 AND params_key = $3",
    )
    .bind(recording_id)
    .bind(stage)
    .bind(params_key)
    .fetch_optional(&db.reader)
    .await?)
}

/// Every artifact of a recording, newest first.
pub async fn list(db: &Db, recording_id: &str) -> Result<Vec<ArtifactRow>, StoreError> {
    Ok(sqlx::query_as::<_, ArtifactRow>(
        "SELECT * FROM artifacts WHERE recording_id = $1 ORDER BY created_at DESC",
    )
    .bind(recording_id)
    .fetch_all(&db.reader)
    .await?)
}

/// Records a finished artifact; a row that exists already (a concurrent run) is kept.
pub async fn insert(db: &Db, row: &ArtifactRow) -> Result<(), StoreError> {
    let mut tx = db.begin_write().await?;
    sqlx::query(
        "INSERT INTO artifacts (recording_id, stage, params_key, params_json, path, summary_json) \
         VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT DO NOTHING",
    )
    .bind(&row.recording_id)
    .bind(&row.stage)
    .bind(&row.params_key)
    .bind(&row.params_json)
    .bind(&row.path)
    .bind(&row.summary_json)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(())
}
