//! Model versions, clusterings and cluster assignments. A version's files (weights, config,
//! curve) sit in a folder under the data directory; its row records where, how it was made
//! (config, metrics) and where it came from (dataset, job, parent, clustering).

use serde::Serialize;

pub use crate::audio::roughness::ClusterRoughness;

use super::db::{Backend, Db, StoreError};
use super::{page_fetch_limit, SeqPage, Sequenced};

/// What a model version is a version of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    Audio,
    Segmentation,
}

impl ModelKind {
    pub fn as_str(self) -> &'static str {
        match self {
            ModelKind::Audio => "audio",
            ModelKind::Segmentation => "segmentation",
        }
    }
}

#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct ModelRow {
    pub seq: i64,
    pub id: String,
    pub kind: String,
    pub dataset_id: Option<String>,
    pub job_id: Option<String>,
    pub parent_id: Option<String>,
    pub clustering_id: Option<String>,
    pub path: String,
    pub config_json: String,
    pub metrics_json: String,
    pub created_at: String,
}

impl Sequenced for ModelRow {
    fn seq(&self) -> i64 {
        self.seq
    }
}

/// A version to record; its folder is already in place.
#[derive(Debug, Clone, PartialEq)]
pub struct NewModel {
    pub id: String,
    pub kind: ModelKind,
    pub dataset_id: Option<String>,
    pub job_id: Option<String>,
    pub parent_id: Option<String>,
    pub clustering_id: Option<String>,
    pub path: String,
    pub config_json: String,
    pub metrics_json: String,
}

pub async fn insert_model(db: &Db, new: &NewModel) -> Result<ModelRow, StoreError> {
    let mut tx = db.begin_write().await?;
    sqlx::query(
        "INSERT INTO models (id, kind, dataset_id, job_id, parent_id, clustering_id, path, config_json, metrics_json) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
    )
    .bind(&new.id)
    .bind(new.kind.as_str())
    .bind(&new.dataset_id)
    .bind(&new.job_id)
    .bind(&new.parent_id)
    .bind(&new.clustering_id)
    .bind(&new.path)
    .bind(&new.config_json)
    .bind(&new.metrics_json)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    get_model(db, new.kind, &new.id)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("model {} vanished after insert", new.id)))
}

/// The version `id` of this kind (a segmentation id asked as audio is not found).
pub async fn get_model(db: &Db, kind: ModelKind, id: &str) -> Result<Option<ModelRow>, StoreError> {
    Ok(
        sqlx::query_as::<_, ModelRow>("SELECT * FROM models WHERE id = $1 AND kind = $2")
            .bind(id)
            .bind(kind.as_str())
            .fetch_optional(&db.reader)
            .await?,
    )
}

/// A page of versions of a kind, oldest first, optionally of one dataset.
pub async fn list_models(
    db: &Db,
    kind: ModelKind,
    dataset_id: Option<&str>,
    after_seq: i64,
    limit: u32,
) -> Result<SeqPage<ModelRow>, StoreError> {
    let rows = sqlx::query_as::<_, ModelRow>(
        "SELECT * FROM models WHERE kind = $1 AND ($2 IS NULL OR dataset_id = $3) AND seq > $4 ORDER BY seq LIMIT $5",
    )
    .bind(kind.as_str())
    .bind(dataset_id)
    .bind(dataset_id)
    .bind(after_seq)
    .bind(page_fetch_limit(limit))
    .fetch_all(&db.reader)
    .await?;
    Ok(SeqPage::from_overfetch(rows, limit))
}

/// The id of the newest version of `kind` made for a dataset.
pub async fn newest_model_id(
    db: &Db,
    kind: ModelKind,
    dataset_id: &str,
) -> Result<Option<String>, StoreError> {
    let row: Option<(String,)> = sqlx::query_as(
        "SELECT id FROM models WHERE kind = $1 AND dataset_id = $2 ORDER BY seq DESC LIMIT 1",
    )
    .bind(kind.as_str())
    .bind(dataset_id)
    .fetch_optional(&db.reader)
    .await?;
    Ok(row.map(|(id,)| id))
}

/// The id of the newest clustering of a dataset.
pub async fn newest_clustering_id(db: &Db, dataset_id: &str) -> Result<Option<String>, StoreError> {
    let row: Option<(String,)> = sqlx::query_as(
        "SELECT id FROM clusterings WHERE dataset_id = $1 ORDER BY seq DESC LIMIT 1",
    )
    .bind(dataset_id)
    .fetch_optional(&db.reader)
    .await?;
    Ok(row.map(|(id,)| id))
}

#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct ClusteringRow {
    pub seq: i64,
    pub id: String,
    pub dataset_id: Option<String>,
    pub audio_model_id: Option<String>,
    pub job_id: Option<String>,
    pub num_classes: i64,
    pub names_json: String,
    pub path: String,
    pub metrics_json: String,
    pub created_at: String,
    /// The traversal costs a person set (`POST /v1/routes`'s cost object), when set.
    pub costs_json: Option<String>,
    /// Each cluster's acoustic roughness ([`ClusterRoughness`] by index), `None` in
    /// clusterings made before it was measured.
    pub roughness_json: Option<String>,
}

/// Traversal costs by cluster index (as text) or `unknown`; `None` is impassable.
pub type ClusterCosts = std::collections::BTreeMap<String, Option<f64>>;

impl Sequenced for ClusteringRow {
    fn seq(&self) -> i64 {
        self.seq
    }
}

impl ClusteringRow {
    /// The cluster names (`None` where unnamed), one per cluster.
    pub fn names(&self) -> Vec<Option<String>> {
        serde_json::from_str(&self.names_json)
            .unwrap_or_else(|_| vec![None; self.num_classes.max(0) as usize])
    }

    /// The costs a person set, if any (a row that does not parse counts as none).
    pub fn costs(&self) -> Option<ClusterCosts> {
        serde_json::from_str(self.costs_json.as_deref()?).ok()
    }

    /// Each cluster's roughness, if measured (a row that does not parse, or holds another
    /// count than the clusters, counts as none).
    pub fn roughness(&self) -> Option<Vec<ClusterRoughness>> {
        let r: Vec<ClusterRoughness> =
            serde_json::from_str(self.roughness_json.as_deref()?).ok()?;
        (r.len() as i64 == self.num_classes).then_some(r)
    }
}

/// One clip's cluster (the contract's assignment row).
#[derive(Debug, Clone, PartialEq, Serialize, sqlx::FromRow)]
pub struct AssignmentRow {
    pub recording_id: String,
    pub clip_index: i64,
    pub t_start: f64,
    pub t_end: f64,
    pub cluster: i64,
    /// How clearly the clip belongs to its cluster, in [0, 1]; absent in clusterings made
    /// before it was recorded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub confidence: Option<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct NewClustering {
    pub id: String,
    pub dataset_id: Option<String>,
    pub audio_model_id: Option<String>,
    pub job_id: Option<String>,
    pub num_classes: u32,
    pub path: String,
    pub metrics_json: String,
    pub assignments: Vec<AssignmentRow>,
    /// Each cluster's acoustic roughness, by index; `None` when not measured.
    pub roughness: Option<Vec<ClusterRoughness>>,
}

/// Records a clustering with all its assignments in one transaction.
pub async fn insert_clustering(db: &Db, new: &NewClustering) -> Result<ClusteringRow, StoreError> {
    let names = serde_json::to_string(&vec![None::<String>; new.num_classes as usize])
        .map_err(|e| StoreError::Corrupt(e.to_string()))?;
    let roughness = new
        .roughness
        .as_ref()
        .map(serde_json::to_string)
        .transpose()
        .map_err(|e| StoreError::Corrupt(e.to_string()))?;
    let mut tx = db.begin_write().await?;
    sqlx::query(
        "INSERT INTO clusterings (id, dataset_id, audio_model_id, job_id, num_classes, names_json, path, metrics_json, roughness_json) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
    )
    .bind(&new.id)
    .bind(&new.dataset_id)
    .bind(&new.audio_model_id)
    .bind(&new.job_id)
    .bind(i64::from(new.num_classes))
    .bind(&names)
    .bind(&new.path)
    .bind(&new.metrics_json)
    .bind(&roughness)
    .execute(&mut *tx)
    .await?;
    for a in &new.assignments {
        sqlx::query(
            "INSERT INTO cluster_assignments (clustering_id, recording_id, clip_index, t_start, t_end, cluster, confidence) VALUES ($1, $2, $3, $4, $5, $6, $7)",
        )
        .bind(&new.id)
        .bind(&a.recording_id)
        .bind(a.clip_index)
        .bind(a.t_start)
        .bind(a.t_end)
        .bind(a.cluster)
        .bind(a.confidence)
        .execute(&mut *tx)
        .await?;
    }
    tx.commit().await?;
    get_clustering(db, &new.id)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("clustering {} vanished after insert", new.id)))
}

pub async fn get_clustering(db: &Db, id: &str) -> Result<Option<ClusteringRow>, StoreError> {
    Ok(
        sqlx::query_as::<_, ClusteringRow>("SELECT * FROM clusterings WHERE id = $1")
            .bind(id)
            .fetch_optional(&db.reader)
            .await?,
    )
}

pub async fn list_clusterings(
    db: &Db,
    dataset_id: Option<&str>,
    after_seq: i64,
    limit: u32,
) -> Result<SeqPage<ClusteringRow>, StoreError> {
    let rows = sqlx::query_as::<_, ClusteringRow>(
        "SELECT * FROM clusterings WHERE ($1 IS NULL OR dataset_id = $2) AND seq > $3 ORDER BY seq LIMIT $4",
    )
    .bind(dataset_id)
    .bind(dataset_id)
    .bind(after_seq)
    .bind(page_fetch_limit(limit))
    .fetch_all(&db.reader)
    .await?;
    Ok(SeqPage::from_overfetch(rows, limit))
}

/// Replaces the cluster names; `None` if there is no such clustering.
pub async fn set_names(
    db: &Db,
    id: &str,
    names: &[Option<String>],
) -> Result<Option<ClusteringRow>, StoreError> {
    let sql = "UPDATE clusterings SET names_json = $1 WHERE id = $2";
    update_clustering(db, id, sql, names).await
}

/// Runs `sql`, an update of one JSON column, with `value` as JSON and `id`; the updated row,
/// or `None` when there is no such clustering.
async fn update_clustering(
    db: &Db,
    id: &str,
    sql: &'static str,
    value: &(impl Serialize + ?Sized),
) -> Result<Option<ClusteringRow>, StoreError> {
    let text = serde_json::to_string(value).map_err(|e| StoreError::Corrupt(e.to_string()))?;
    let mut tx = db.begin_write().await?;
    let done = sqlx::query(sql)
        .bind(&text)
        .bind(id)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    if done.rows_affected() == 0 {
        return Ok(None);
    }
    get_clustering(db, id).await
}

/// Stores the traversal costs of a clustering's clusters; `None` when there is no such
/// clustering.
pub async fn set_costs(
    db: &Db,
    id: &str,
    costs: &ClusterCosts,
) -> Result<Option<ClusteringRow>, StoreError> {
    let sql = "UPDATE clusterings SET costs_json = $1 WHERE id = $2";
    update_clustering(db, id, sql, costs).await
}

/// Every assignment of a clustering in dataset order of recordings, then clip order; or of
/// one recording.
pub async fn assignments(
    db: &Db,
    clustering_id: &str,
    recording_id: Option<&str>,
) -> Result<Vec<AssignmentRow>, StoreError> {
    Ok(sqlx::query_as::<_, AssignmentRow>(
        "SELECT a.recording_id, a.clip_index, a.t_start, a.t_end, a.cluster, a.confidence FROM cluster_assignments a \
         JOIN clusterings c ON c.id = a.clustering_id \
         LEFT JOIN dataset_recordings d ON d.dataset_id = c.dataset_id AND d.recording_id = a.recording_id \
         WHERE a.clustering_id = $1 AND ($2 IS NULL OR a.recording_id = $3) \
         ORDER BY d.position, a.recording_id, a.clip_index",
    )
    .bind(clustering_id)
    .bind(recording_id)
    .bind(recording_id)
    .fetch_all(&db.reader)
    .await?)
}

/// Cluster sizes of a clustering, by cluster index.
pub async fn cluster_sizes(db: &Db, clustering: &ClusteringRow) -> Result<Vec<u64>, StoreError> {
    let rows: Vec<(i64, i64)> = sqlx::query_as(
        "SELECT cluster, COUNT(*) FROM cluster_assignments WHERE clustering_id = $1 GROUP BY cluster",
    )
    .bind(&clustering.id)
    .fetch_all(&db.reader)
    .await?;
    let mut sizes = vec![0u64; clustering.num_classes.max(0) as usize];
    for (cluster, count) in rows {
        if let Some(s) = sizes.get_mut(cluster as usize) {
            *s = count as u64;
        }
    }
    Ok(sizes)
}

/// The file in a clustering's folder holding its clips' embeddings: little-endian f32 rows,
/// one per assignment in the order of [`assignments`] (the cluster job writes both so).
pub const EMBEDDINGS_FILE: &str = "embeddings.f32";

/// Reads `rows` equal rows of embeddings from `path`; a file that does not split into them is
/// corrupt.
pub fn read_embeddings(path: &std::path::Path, rows: usize) -> Result<Vec<Vec<f32>>, StoreError> {
    let bytes = std::fs::read(path).map_err(|source| StoreError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let values = bytes.len() / 4;
    if rows == 0 || bytes.len() % 4 != 0 || values % rows != 0 || values == 0 {
        return Err(StoreError::Corrupt(format!(
            "{}: {} bytes do not hold {rows} rows of f32",
            path.display(),
            bytes.len()
        )));
    }
    let floats: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(floats
        .chunks_exact(values / rows)
        .map(<[f32]>::to_vec)
        .collect())
}

/// Of each recording, the newest clustering that assigned its clips and how many fell into
/// each of its clusters (by index); recordings never clustered are absent.
pub async fn newest_cluster_counts(
    db: &Db,
    recording_ids: &[String],
) -> Result<std::collections::HashMap<String, (ClusteringRow, Vec<u64>)>, StoreError> {
    let ids =
        serde_json::to_string(recording_ids).map_err(|e| StoreError::Corrupt(e.to_string()))?;
    // Each (recording, clustering) pair is a seek on the assignments' primary key, which has
    // no index by recording alone; CROSS JOIN keeps that order.
    macro_rules! newest_counts {
        ($ids:literal) => {
            concat!(
                "WITH newest AS (SELECT r.value AS recording_id, MAX(c.seq) AS seq FROM ",
                $ids,
                " CROSS JOIN clusterings c WHERE EXISTS (SELECT 1 FROM cluster_assignments a \
                 WHERE a.clustering_id = c.id AND a.recording_id = r.value) GROUP BY r.value) \
                 SELECT n.recording_id, c.id, a.cluster, COUNT(*) FROM newest n \
                 CROSS JOIN clusterings c CROSS JOIN cluster_assignments a \
                 WHERE c.seq = n.seq AND a.clustering_id = c.id \
                 AND a.recording_id = n.recording_id GROUP BY n.recording_id, c.id, a.cluster"
            )
        };
    }
    let sql = match db.backend() {
        Backend::Sqlite => newest_counts!("json_each($1) r"),
        Backend::Postgres => newest_counts!("json_array_elements_text($1::json) AS r(value)"),
    };
    let rows: Vec<(String, String, i64, i64)> =
        sqlx::query_as(sql).bind(ids).fetch_all(&db.reader).await?;
    let mut clusterings: std::collections::HashMap<String, ClusteringRow> = Default::default();
    let mut out: std::collections::HashMap<String, (ClusteringRow, Vec<u64>)> = Default::default();
    for (recording_id, clustering_id, cluster, count) in rows {
        if !clusterings.contains_key(&clustering_id) {
            let Some(row) = get_clustering(db, &clustering_id).await? else {
                continue;
            };
            clusterings.insert(clustering_id.clone(), row);
        }
        let row = &clusterings[&clustering_id];
        let (_, counts) = out
            .entry(recording_id)
            .or_insert_with(|| (row.clone(), vec![0; row.num_classes.max(0) as usize]));
        if let Some(c) = usize::try_from(cluster)
            .ok()
            .and_then(|c| counts.get_mut(c))
        {
            *c = count as u64;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn recording(db: &Db, id: &str) {
        sqlx::query(
            "INSERT INTO recordings (id, archive_sha256, archive_size, archive_format, robot_id, \
             manifest_json, bev_json, bev_source, clips, frames, skipped_clips, skipped_frames, \
             summary_json) VALUES ($1, $2, 1, 'tar', 'r', '{}', '{}', 'manifest', 4, 4, 0, 0, '{}')",
        )
        .bind(id)
        .bind(format!("sha-{id}"))
        .execute(&db.writer)
        .await
        .unwrap();
    }

    fn clustering(id: &str, k: u32, clips: &[(&str, i64)]) -> NewClustering {
        NewClustering {
            id: id.into(),
            dataset_id: None,
            audio_model_id: None,
            job_id: None,
            num_classes: k,
            path: format!("clusterings/{id}"),
            metrics_json: "{}".into(),
            assignments: clips
                .iter()
                .enumerate()
                .map(|(i, &(recording, cluster))| AssignmentRow {
                    recording_id: recording.into(),
                    clip_index: i as i64,
                    t_start: i as f64,
                    t_end: i as f64 + 0.5,
                    cluster,
                    confidence: None,
                })
                .collect(),
            roughness: None,
        }
    }

    #[tokio::test]
    async fn cluster_counts_come_from_each_recordings_newest_clustering() {
        let dir = tempfile::tempdir().unwrap();
        let db = Db::open(&dir.path().join("t.db")).await.unwrap();
        for id in ["a", "b", "c"] {
            recording(&db, id).await;
        }
        let old = clustering("old", 2, &[("a", 0), ("a", 0), ("b", 1)]);
        insert_clustering(&db, &old).await.unwrap();
        let new = clustering("new", 3, &[("a", 2), ("a", 1), ("a", 2)]);
        insert_clustering(&db, &new).await.unwrap();
        let ids = ["a", "b", "c"].map(String::from);
        let counts = newest_cluster_counts(&db, &ids).await.unwrap();
        let of = |id: &str| counts.get(id).map(|(row, n)| (row.id.as_str(), n.clone()));
        assert_eq!(of("a"), Some(("new", vec![0, 1, 2])));
        assert_eq!(of("b"), Some(("old", vec![0, 1])));
        assert_eq!(of("c"), None);
    }

    #[tokio::test]
    async fn roughness_reads_back_and_old_clusterings_have_none() {
        let dir = tempfile::tempdir().unwrap();
        let db = Db::open(&dir.path().join("t.db")).await.unwrap();
        let old = insert_clustering(&db, &clustering("old", 2, &[]))
            .await
            .unwrap();
        assert_eq!(old.roughness(), None);
        let measured = vec![
            ClusterRoughness {
                roughness_db: Some(-31.5),
                clips: 4,
            },
            ClusterRoughness {
                roughness_db: None,
                clips: 0,
            },
        ];
        let new = NewClustering {
            roughness: Some(measured.clone()),
            ..clustering("new", 2, &[])
        };
        let row = insert_clustering(&db, &new).await.unwrap();
        assert_eq!(row.roughness(), Some(measured));
    }

    #[test]
    fn embeddings_split_into_their_rows_or_are_corrupt() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(EMBEDDINGS_FILE);
        let values: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        std::fs::write(&path, &values).unwrap();
        let rows = read_embeddings(&path, 3).unwrap();
        assert_eq!(rows, vec![vec![1.0, 2.0], vec![3.0, 4.0], vec![5.0, 6.0]]);
        assert!(matches!(
            read_embeddings(&path, 4),
            Err(StoreError::Corrupt(_))
        ));
        assert!(matches!(
            read_embeddings(&path, 0),
            Err(StoreError::Corrupt(_))
        ));
        std::fs::write(&path, &values[..5]).unwrap();
        assert!(matches!(
            read_embeddings(&path, 1),
            Err(StoreError::Corrupt(_))
        ));
        let missing = dir.path().join("none");
        assert!(matches!(
            read_embeddings(&missing, 1),
            Err(StoreError::Io { .. })
        ));
    }
}
