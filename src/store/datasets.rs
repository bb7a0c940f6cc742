//! Datasets: a named list of recordings with the number of terrain classes (K of the
//! clustering) and the audio clip length that the method's stages use.

use super::db::{Db, IntFlag, StoreError};
use super::{page_fetch_limit, SeqPage, Sequenced};
use crate::clustering::k_choice::KCriterion;

#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct DatasetRow {
    pub seq: i64,
    pub id: String,
    pub name: String,
    pub num_classes: i64,
    pub clip_seconds: f64,
    pub created_at: String,
    /// How K is chosen when the dataset leaves it to the data (`KCriterion`'s name); `None`
    /// when `num_classes` is the terrains' K.
    pub k_criterion: Option<String>,
    /// Whether new recordings uploaded to the dataset start an `adapt` job.
    #[sqlx(try_from = "IntFlag")]
    pub auto_adapt: bool,
}

impl DatasetRow {
    /// The terrain classes the dataset asks for.
    pub fn classes(&self) -> Result<DatasetClasses, StoreError> {
        let k = usize::try_from(self.num_classes)
            .map_err(|_| StoreError::Corrupt(format!("dataset {}: num_classes", self.id)))?;
        match &self.k_criterion {
            None => Ok(DatasetClasses::Given(k)),
            Some(name) => Ok(DatasetClasses::Chosen {
                criterion: name.parse().map_err(|e| {
                    StoreError::Corrupt(format!("dataset {}: k_criterion: {e}", self.id))
                })?,
                visual_k: k,
            }),
        }
    }
}

/// A dataset's K: given, or chosen from the audio embeddings by a criterion (the visual
/// clusters that form triplets then keep `visual_k`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatasetClasses {
    Given(usize),
    Chosen {
        criterion: KCriterion,
        visual_k: usize,
    },
}

impl DatasetClasses {
    /// The K of the visual clusters that form triplets.
    pub fn visual_k(self) -> usize {
        match self {
            DatasetClasses::Given(k) => k,
            DatasetClasses::Chosen { visual_k, .. } => visual_k,
        }
    }
}

impl Sequenced for DatasetRow {
    fn seq(&self) -> i64 {
        self.seq
    }
}

/// A dataset with its recordings in the order given at creation.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub row: DatasetRow,
    pub recording_ids: Vec<String>,
}

impl Sequenced for Dataset {
    fn seq(&self) -> i64 {
        self.row.seq
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct NewDataset {
    pub name: String,
    pub recording_ids: Vec<String>,
    /// The terrains' K, or with `k_criterion` the visual clusters' K.
    pub num_classes: u32,
    pub clip_seconds: f64,
    pub k_criterion: Option<KCriterion>,
    pub auto_adapt: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub enum CreateOutcome {
    Created(Dataset),
    /// `recording_ids[index]` names no stored recording.
    UnknownRecording {
        index: usize,
        id: String,
    },
}

/// `SELECT <every column> FROM datasets <rest>`, as one literal (sqlx wants static SQL).
macro_rules! select_dataset {
    ($rest:literal) => {
        concat!(
            "SELECT seq, id, name, num_classes, clip_seconds, created_at, k_criterion, auto_adapt \
             FROM datasets ",
            $rest
        )
    };
}

async fn recording_ids(db: &Db, dataset_id: &str) -> Result<Vec<String>, StoreError> {
    let rows: Vec<(String,)> = sqlx::query_as(
        "SELECT recording_id FROM dataset_recordings WHERE dataset_id = $1 ORDER BY position",
    )
    .bind(dataset_id)
    .fetch_all(&db.reader)
    .await?;
    Ok(rows.into_iter().map(|(r,)| r).collect())
}

/// Creates a dataset; the recordings must exist (checked inside the write transaction, so a
/// concurrent delete cannot slip between the check and the insert).
pub async fn create(db: &Db, new: &NewDataset) -> Result<CreateOutcome, StoreError> {
    let id = uuid::Uuid::new_v4().to_string();
    let mut tx = db.begin_write().await?;
    for (index, recording_id) in new.recording_ids.iter().enumerate() {
        let exists: Option<(i64,)> = sqlx::query_as("SELECT 1 FROM recordings WHERE id = $1")
            .bind(recording_id)
            .fetch_optional(&mut *tx)
            .await?;
        if exists.is_none() {
            return Ok(CreateOutcome::UnknownRecording {
                index,
                id: recording_id.clone(),
            });
        }
    }
    sqlx::query(
        "INSERT INTO datasets (id, name, num_classes, clip_seconds, k_criterion, auto_adapt) \
         VALUES ($1, $2, $3, $4, $5, $6)",
    )
    .bind(&id)
    .bind(&new.name)
    .bind(i64::from(new.num_classes))
    .bind(new.clip_seconds)
    .bind(new.k_criterion.map(KCriterion::as_str))
    .bind(i64::from(new.auto_adapt))
    .execute(&mut *tx)
    .await?;
    for (position, recording_id) in new.recording_ids.iter().enumerate() {
        sqlx::query(
            "INSERT INTO dataset_recordings (dataset_id, recording_id, position) VALUES ($1, $2, $3)",
        )
        .bind(&id)
        .bind(recording_id)
        .bind(position as i64)
        .execute(&mut *tx)
        .await?;
    }
    tx.commit().await?;
    let dataset = get(db, &id)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("dataset {id} vanished after insert")))?;
    Ok(CreateOutcome::Created(dataset))
}

/// Sets whether new recordings uploaded to the dataset start an `adapt` job; `None` when
/// there is no such dataset.
pub async fn set_auto_adapt(
    db: &Db,
    id: &str,
    auto_adapt: bool,
) -> Result<Option<Dataset>, StoreError> {
    let mut tx = db.begin_write().await?;
    let changed = sqlx::query("UPDATE datasets SET auto_adapt = $1 WHERE id = $2")
        .bind(i64::from(auto_adapt))
        .bind(id)
        .execute(&mut *tx)
        .await?
        .rows_affected();
    tx.commit().await?;
    if changed == 0 {
        return Ok(None);
    }
    get(db, id).await
}

pub async fn get(db: &Db, id: &str) -> Result<Option<Dataset>, StoreError> {
    let row = sqlx::query_as::<_, DatasetRow>(select_dataset!("WHERE id = $1"))
        .bind(id)
        .fetch_optional(&db.reader)
        .await?;
    match row {
        None => Ok(None),
        Some(row) => {
            let recording_ids = recording_ids(db, &row.id).await?;
            Ok(Some(Dataset { row, recording_ids }))
        }
    }
}

/// A page of datasets in creation order after `after_seq`.
pub async fn list(db: &Db, after_seq: i64, limit: u32) -> Result<SeqPage<Dataset>, StoreError> {
    let rows =
        sqlx::query_as::<_, DatasetRow>(select_dataset!("WHERE seq > $1 ORDER BY seq LIMIT $2"))
            .bind(after_seq)
            .bind(page_fetch_limit(limit))
            .fetch_all(&db.reader)
            .await?;
    let page = SeqPage::from_overfetch(rows, limit);
    let mut datasets = Vec::with_capacity(page.rows.len());
    for row in page.rows {
        let recording_ids = recording_ids(db, &row.id).await?;
        datasets.push(Dataset { row, recording_ids });
    }
    Ok(SeqPage {
        rows: datasets,
        next_seq: page.next_seq,
    })
}
