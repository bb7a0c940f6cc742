//! `/v1/recordings`: upload (streamed to a temp file while hashing, then unpacked, validated
//! and stored), listing, metadata and delete. The work is in [`crate::recording`] (unpacking
//! and validation) and [`crate::store::recordings`] (storing); this module maps HTTP to them.

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, Method, StatusCode};
use axum::routing::on;
use futures::StreamExt;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

use super::auth::{Admin, Authorized, Read, Upload};
use super::limits::Compute;
use super::{ApiError, AppJson, AppQuery, BodyKind, Location, RouteSpec};
use crate::recording::archive::{self, ArchiveError, ArchiveFormat, ExtractLimits, ExtractedFile};
use crate::recording::bag::{self, BagError, BagOptions, BagReport, MCAP_MAGIC};
use crate::recording::bundle::{self, BundleError, ValidateOptions, ValidatedBundle};
use crate::service::AppState;
use crate::store::recordings::{
    self as store, DeleteOutcome, NewRecording, RecordingRow, StoreOutcome,
};
use crate::store::SeqPage;

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::POST,
        path: "/v1/recordings",
        body: BodyKind::Upload,
        compute: Compute::Light,
        handler: |f| on(f, create),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/recordings",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, list),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/recordings/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, get),
    },
    RouteSpec {
        method: Method::DELETE,
        path: "/v1/recordings/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, delete),
    },
];

/// A recording as the API shows it; the first fields are the contract's.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RecordingView {
    pub id: String,
    pub clips: i64,
    pub frames: i64,
    pub bev: serde_json::Value,
    pub skipped: Skipped,
    /// `manifest` or `derived`.
    pub bev_source: String,
    pub robot_id: String,
    pub name: Option<String>,
    pub sha256: String,
    pub size_bytes: i64,
    pub format: String,
    /// Audio format and the time spans of audio, frames and poses.
    pub summary: serde_json::Value,
    pub created_at: String,
    /// Its clips' shares of the clusters of the newest clustering that assigned them (in
    /// listings and `GET`); absent before one did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class_shares: Option<super::models::ClassShares>,
    /// The `adapt` job a new recording uploaded with `?dataset_id=` started (in the upload's
    /// answer only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adapt_job_id: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Skipped {
    pub clips: i64,
    pub frames: i64,
}

fn parse_stored_json(text: &str, column: &str) -> Result<serde_json::Value, ApiError> {
    serde_json::from_str(text)
        .map_err(|e| ApiError::internal("store-corrupt", format!("recordings.{column}: {e}")))
}

impl RecordingView {
    fn from_row(row: RecordingRow) -> Result<Self, ApiError> {
        Ok(Self {
            bev: parse_stored_json(&row.bev_json, "bev_json")?,
            summary: parse_stored_json(&row.summary_json, "summary_json")?,
            id: row.id,
            clips: row.clips,
            frames: row.frames,
            skipped: Skipped {
                clips: row.skipped_clips,
                frames: row.skipped_frames,
            },
            bev_source: row.bev_source,
            robot_id: row.robot_id,
            name: row.name,
            sha256: row.archive_sha256,
            size_bytes: row.archive_size,
            format: row.archive_format,
            created_at: row.created_at,
            class_shares: None,
            adapt_job_id: None,
        })
    }
}

/// Maps a rejected bundle to its problem. Exhaustive: a new kind of rejection must choose.
fn bundle_problem(error: BundleError) -> ApiError {
    let at = error.location();
    let location = Location {
        file: at.file,
        line: at.line,
        field: at.field,
    };
    let detail = error.to_string();
    let bad = |slug| ApiError::BadRequest {
        slug,
        detail: detail.clone(),
        location: location.clone(),
    };
    let invalid = |slug| ApiError::Unprocessable {
        slug,
        detail: detail.clone(),
        location: location.clone(),
    };
    match &error {
        BundleError::Archive(e) => match e {
            ArchiveError::Unreadable { .. } => bad("archive-unreadable"),
            ArchiveError::UnsafePath { .. } | ArchiveError::NotARegularFile { .. } => {
                bad("unsafe-archive-entry")
            }
            ArchiveError::Duplicate { .. } => bad("duplicate-archive-entry"),
            ArchiveError::TooManyEntries { .. }
            | ArchiveError::TooLarge { .. }
            | ArchiveError::TarGuard(_) => ApiError::UnpackedTooLarge {
                detail: detail.clone(),
                location: location.clone(),
            },
            ArchiveError::Io { source, .. } => ApiError::io("ingest-io", source, &detail),
        },
        BundleError::Bag(e) => match e {
            BagError::Corrupt { .. } => invalid("bag-corrupt"),
            BagError::Decode { .. } => invalid("bag-message-undecodable"),
            BagError::NoTopic { .. } => invalid("bag-topic-missing"),
            BagError::AmbiguousTopic { .. } => invalid("bag-topic-ambiguous"),
            BagError::TopicNotFound { .. } => invalid("bag-topic-not-found"),
            BagError::MessageEncoding { .. } => invalid("bag-message-encoding"),
            BagError::SampleFormat { .. } => invalid("bag-sample-format"),
            BagError::Audio(_) => invalid("bag-audio"),
            BagError::Camera(_) => invalid("bag-camera-model"),
            BagError::Image { .. } => invalid("bag-image"),
            BagError::Transforms { .. } => invalid("bag-transforms"),
            BagError::Parameter { .. } => invalid("bag-parameter"),
            BagError::NoMcapFile { .. } => invalid("bag-no-mcap-file"),
            BagError::TooManyFrames { .. } => ApiError::UnpackedTooLarge {
                detail: detail.clone(),
                location: location.clone(),
            },
            BagError::Io { source, .. } => ApiError::io("ingest-io", source, &detail),
        },
        BundleError::MissingFile { .. } => invalid("missing-file"),
        BundleError::Manifest { .. } => invalid("invalid-manifest"),
        BundleError::Audio { .. } => invalid("invalid-audio"),
        BundleError::FramesIndex { .. } => invalid("invalid-frames-index"),
        BundleError::Image { .. } => invalid("invalid-image"),
        BundleError::Poses { .. } => invalid("invalid-poses"),
        BundleError::NotText { .. } | BundleError::TextTooLarge { .. } => {
            invalid("invalid-text-file")
        }
        BundleError::NoOverlap { .. } => invalid("time-spans-disjoint"),
        BundleError::NoBev => invalid("no-bev"),
        BundleError::Io { source, .. } => ApiError::io("ingest-io", source, &detail),
    }
}

/// Why reading the body stopped: the body limit, the body timeout, or the client.
pub(super) fn body_error(
    error: axum::Error,
    limit_bytes: u64,
    timeout: std::time::Duration,
) -> ApiError {
    let inner = error.into_inner();
    let mut source: Option<&(dyn std::error::Error + 'static)> = Some(inner.as_ref());
    while let Some(e) = source {
        if e.is::<http_body_util::LengthLimitError>() {
            return ApiError::PayloadTooLarge { limit_bytes };
        }
        if e.is::<tower_http::timeout::TimeoutError>() {
            return ApiError::Timeout(timeout);
        }
        source = e.source();
    }
    ApiError::bad_request(
        "upload-interrupted",
        format!("reading the body failed: {inner}"),
    )
}

/// The upload on disk: a temp file in the blob store's tmp dir, removed when dropped.
pub struct ReceivedUpload {
    pub file: tempfile::NamedTempFile,
    pub sha256: String,
    pub size: u64,
}

/// Streams the body to a temp file while hashing it; memory use is one chunk plus a buffer.
async fn receive(state: &AppState, body: Body) -> Result<ReceivedUpload, ApiError> {
    let limit_bytes = state.ingest.max_upload_bytes;
    let tmp_dir = state.blobs.tmp_dir();
    let tmp = tempfile::NamedTempFile::new_in(&tmp_dir)
        .map_err(|e| ApiError::io("upload-tmp", &e, format!("{}: {e}", tmp_dir.display())))?;
    let write_err = |e: std::io::Error| ApiError::io("upload-write", &e, &e);
    let file = tmp.reopen().map_err(write_err)?;
    let mut writer = tokio::io::BufWriter::with_capacity(1 << 20, tokio::fs::File::from_std(file));
    let mut hasher = Sha256::new();
    let mut size = 0u64;
    let mut stream = body.into_data_stream();
    while let Some(chunk) = stream.next().await {
        let chunk =
            chunk.map_err(|e| body_error(e, limit_bytes, state.ingest.upload_body_timeout))?;
        size += chunk.len() as u64;
        if size > limit_bytes {
            return Err(ApiError::PayloadTooLarge { limit_bytes });
        }
        hasher.update(&chunk);
        writer.write_all(&chunk).await.map_err(write_err)?;
    }
    writer.flush().await.map_err(write_err)?;
    if size == 0 {
        return Err(ApiError::bad_request(
            "empty-body",
            "the request body is empty",
        ));
    }
    Ok(ReceivedUpload {
        file: tmp,
        sha256: hex::encode(hasher.finalize()),
        size,
    })
}

/// What a `POST /v1/recordings` body is: a bundle archive (or an archived rosbag2 folder), or
/// one MCAP file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UploadFormat {
    Archive(ArchiveFormat),
    Mcap,
}

const MCAP_MEDIA_TYPE: &str = "application/x-mcap";
pub const ACCEPTED: &str =
    "application/x-tar, application/gzip, application/zip or application/x-mcap";

impl UploadFormat {
    pub fn from_media_type(content_type: &str) -> Option<Self> {
        let essence = content_type.split(';').next().unwrap_or("").trim();
        if essence.eq_ignore_ascii_case(MCAP_MEDIA_TYPE) {
            return Some(Self::Mcap);
        }
        ArchiveFormat::from_media_type(content_type).map(Self::Archive)
    }

    fn sniff(head: &[u8]) -> Option<Self> {
        if head.starts_with(MCAP_MAGIC) {
            return Some(Self::Mcap);
        }
        ArchiveFormat::sniff(head).map(Self::Archive)
    }

    fn as_str(self) -> &'static str {
        match self {
            Self::Archive(a) => a.as_str(),
            Self::Mcap => "mcap",
        }
    }

    /// What the body is, for errors: "a tar.gz archive", "an MCAP file".
    fn describe(self) -> String {
        match self {
            Self::Archive(a) => format!("a {} archive", a.as_str()),
            Self::Mcap => "an MCAP file".to_string(),
        }
    }

    fn media_type(self) -> &'static str {
        match self {
            Self::Archive(a) => a.media_type(),
            Self::Mcap => MCAP_MEDIA_TYPE,
        }
    }
}

fn declared_format(headers: &HeaderMap) -> Result<UploadFormat, ApiError> {
    let content_type = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .ok_or_else(|| ApiError::UnsupportedMediaType {
            detail: format!("a Content-Type of {ACCEPTED} is required"),
        })?;
    UploadFormat::from_media_type(content_type).ok_or_else(|| ApiError::UnsupportedMediaType {
        detail: format!("Content-Type {content_type:?} is not accepted; use {ACCEPTED}"),
    })
}

/// Compares the declared format with the body's magic bytes; `shown` names the body in a
/// bag's problem.
fn check_magic(
    path: &std::path::Path,
    declared: UploadFormat,
    shown: String,
) -> Result<(), ApiError> {
    use std::io::Read;
    let mut head = Vec::with_capacity(512);
    std::fs::File::open(path)
        .and_then(|f| f.take(512).read_to_end(&mut head))
        .map_err(|e| ApiError::internal("upload-read", e))?;
    match UploadFormat::sniff(&head) {
        Some(found) if found == declared => Ok(()),
        Some(found) => Err(ApiError::UnsupportedMediaType {
            detail: format!(
                "Content-Type says {} but the body is {}",
                declared.media_type(),
                found.describe()
            ),
        }),
        // A cut or damaged bag is the contract's 422, like every other bad bag.
        None if declared == UploadFormat::Mcap => Err(bundle_problem(
            BagError::Corrupt {
                file: shown,
                detail: "no MCAP magic at its start".into(),
            }
            .into(),
        )),
        None => Err(ApiError::bad_request(
            "archive-unreadable",
            format!(
                "the body is not a {} archive (no {} signature at its start)",
                declared.as_str(),
                declared.as_str()
            ),
        )),
    }
}

/// The file name a `Content-Disposition: ...; filename="x.mcap"` header gives.
fn disposition_file_name(headers: &HeaderMap) -> Option<String> {
    let value = headers.get(header::CONTENT_DISPOSITION)?.to_str().ok()?;
    value.split(';').find_map(|part| {
        let (key, name) = part.trim().split_once('=')?;
        let name = name.trim().trim_matches('"');
        (key.trim().eq_ignore_ascii_case("filename") && !name.is_empty())
            .then(|| name.rsplit('/').next().unwrap_or(name).to_string())
    })
}

/// How errors name a single MCAP upload sent without a `Content-Disposition` file name.
const UPLOADED_MCAP: &str = "the uploaded MCAP file";

/// How a bag upload is read: the query's choices and the name a missing `robot_id` takes.
struct BagUpload {
    options: BagOptions,
    file_name: Option<String>,
}

impl BagUpload {
    /// The name errors give a single MCAP upload.
    fn shown_name(&self) -> String {
        self.file_name
            .clone()
            .unwrap_or_else(|| UPLOADED_MCAP.to_string())
    }
}

/// Unpacks (or reads the bag) and validates on a blocking thread; the temp dir goes with the
/// result.
fn unpack_and_validate(
    upload_path: &std::path::Path,
    format: UploadFormat,
    bag_upload: &BagUpload,
    state: &AppState,
) -> Result<(tempfile::TempDir, ValidatedBundle, Option<BagReport>), ApiError> {
    let tmp_dir = state.blobs.tmp_dir();
    let dest = tempfile::Builder::new()
        .prefix("unpack-")
        .tempdir_in(&tmp_dir)
        .map_err(|e| ApiError::io("upload-tmp", &e, &e))?;
    let from_bag = |inputs: &[(std::path::PathBuf, String)], bag_name: &str| {
        let out = dest.path().join("from-bag");
        std::fs::create_dir(&out).map_err(|e| ApiError::io("upload-tmp", &e, &e))?;
        let report = bag::convert_named(inputs, bag_name, &bag_upload.options, &out)
            .map_err(|e| bundle_problem(e.into()))?;
        Ok::<_, ApiError>((out, report))
    };
    let (root, files, report) = match format {
        UploadFormat::Mcap => {
            let shown = bag_upload.shown_name();
            let name = bag::bag_name_of(bag_upload.file_name.as_deref().unwrap_or(""));
            let (out, report) = from_bag(&[(upload_path.to_path_buf(), shown)], &name)?;
            (out, report.files.clone(), Some(report))
        }
        UploadFormat::Archive(archive_format) => {
            let unpacked = dest.path().join("unpacked");
            std::fs::create_dir(&unpacked).map_err(|e| ApiError::io("upload-tmp", &e, &e))?;
            let limits = ExtractLimits {
                max_entries: state.ingest.max_entries,
                max_unpacked_bytes: state.ingest.max_unpacked_bytes,
            };
            let files = archive::extract(upload_path, archive_format, &unpacked, limits)
                .map_err(|e| bundle_problem(e.into()))?;
            match bundle::locate_root(&unpacked, &files) {
                Ok((root, files)) => (root, files, None),
                Err(missing) if !files.iter().any(|f| f.path.ends_with(".mcap")) => {
                    return Err(bundle_problem(missing))
                }
                Err(_) => {
                    let paths: Vec<String> = files.iter().map(|f| f.path.clone()).collect();
                    // Errors name each file by its path inside the archive.
                    let mcap_files: Vec<(std::path::PathBuf, String)> =
                        bag::mcap_files_in(&unpacked, &paths)
                            .map_err(|e| bundle_problem(e.into()))?
                            .into_iter()
                            .map(|p| {
                                let shown = p
                                    .strip_prefix(&unpacked)
                                    .unwrap_or(&p)
                                    .display()
                                    .to_string();
                                (p, shown)
                            })
                            .collect();
                    let name = rosbag_folder_name(&files)
                        .or_else(|| bag_upload.file_name.clone())
                        .map_or_else(|| bag::bag_name_of(""), |n| bag::bag_name_of(&n));
                    let (out, report) = from_bag(&mcap_files, &name)?;
                    (out, report.files.clone(), Some(report))
                }
            }
        }
    };
    let options = ValidateOptions {
        max_image_side: state.ingest.max_image_side,
    };
    let validated = bundle::validate_bundle(&root, files, options).map_err(bundle_problem)?;
    Ok((dest, validated, report))
}

/// The rosbag2 folder's name when every file of the archive sits inside one folder.
fn rosbag_folder_name(files: &[ExtractedFile]) -> Option<String> {
    let (first, _) = files.first()?.path.split_once('/')?;
    files
        .iter()
        .all(|f| f.path.split_once('/').is_some_and(|(top, _)| top == first))
        .then(|| first.to_string())
}

fn new_recording(
    upload: &ReceivedUpload,
    format: UploadFormat,
    bundle: &ValidatedBundle,
    bag: Option<&BagReport>,
) -> Result<NewRecording, ApiError> {
    let json = |v: serde_json::Result<String>| v.map_err(|e| ApiError::internal("encode", e));
    let mut summary = serde_json::json!({
        "audio": bundle.audio,
        "spans": bundle.spans,
        "frames_total": bundle.frames.len(),
        "clip_seconds": bundle::SUMMARY_CLIP_SECONDS,
    });
    if let Some(report) = bag {
        summary["bag"] = serde_json::json!({
            "image_topic": report.image_topic,
            "audio_topic": report.audio_topic,
            "world_frame": report.world_frame,
            "base_frame": report.base_frame,
            "poses": report.poses,
        });
    }
    Ok(NewRecording {
        archive_sha256: upload.sha256.clone(),
        archive_size: upload.size,
        archive_format: format.as_str().to_string(),
        robot_id: bundle.manifest.robot_id.clone(),
        name: bundle.manifest.name.clone(),
        manifest_json: json(serde_json::to_string(&bundle.manifest))?,
        bev_json: json(serde_json::to_string(&bundle.bev))?,
        bev_source: bundle.bev_source.as_str().to_string(),
        clips: bundle.clips_kept,
        frames: bundle.frames_kept,
        skipped_clips: bundle.clips_skipped,
        skipped_frames: bundle.frames_skipped,
        summary_json: serde_json::to_string(&summary)
            .map_err(|e| ApiError::internal("encode", e))?,
    })
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ApiError::internal("blocking-task", e))?
}

/// `?dataset_id=` of `POST /v1/recordings` and of a resumable upload's `query` (beyond the
/// contract): the trained dataset the new recording comes to, for adaptation.
#[derive(Debug, Deserialize)]
pub(crate) struct UploadTarget {
    dataset_id: Option<String>,
}

impl UploadTarget {
    /// The dataset named, or a 422 naming the field when there is none of that id.
    pub(crate) async fn dataset(
        &self,
        state: &AppState,
    ) -> Result<Option<crate::store::datasets::Dataset>, ApiError> {
        let Some(id) = &self.dataset_id else {
            return Ok(None);
        };
        let dataset = crate::store::datasets::get(&state.db, id)
            .await?
            .ok_or_else(|| {
                ApiError::unprocessable(
                    "unknown-dataset",
                    format!("no dataset with id {id:?}"),
                    Location::field("dataset_id"),
                )
            })?;
        Ok(Some(dataset))
    }
}

/// [`ingest`], then the adaptation of a new recording to `dataset` (`adapt_job_id`).
pub(crate) async fn ingest_to(
    state: &AppState,
    upload: ReceivedUpload,
    request: IngestRequest,
    dataset: Option<crate::store::datasets::Dataset>,
) -> Result<(StatusCode, RecordingView), ApiError> {
    let (status, mut view) = ingest(state, upload, request).await?;
    if let (StatusCode::CREATED, Some(dataset)) = (status, dataset) {
        view.adapt_job_id = start_adaptation(state, &dataset, &view.id).await?;
    }
    Ok((status, view))
}

/// `POST /v1/recordings`: 201 with the new recording, 200 with the stored one for an archive
/// uploaded before (same SHA-256). With `?dataset_id=D` a new recording starts an `adapt` job
/// on D when D has a segmentation model and its `auto_adapt` is on (`adapt_job_id`).
async fn create(
    _: Authorized<Upload>,
    State(state): State<AppState>,
    AppQuery(options): AppQuery<BagOptions>,
    AppQuery(target): AppQuery<UploadTarget>,
    headers: HeaderMap,
    body: Body,
) -> Result<(StatusCode, AppJson<RecordingView>), ApiError> {
    let format = declared_format(&headers)?;
    let request = IngestRequest {
        format,
        options,
        file_name: disposition_file_name(&headers),
    };
    if let Some(length) = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
    {
        if length > state.ingest.max_upload_bytes {
            return Err(ApiError::PayloadTooLarge {
                limit_bytes: state.ingest.max_upload_bytes,
            });
        }
    }
    let started = std::time::Instant::now();
    let upload = receive(&state, body).await?;
    let received_s = started.elapsed().as_secs_f64();
    // Checked once the body is read: answering before it would break the client's write off
    // (a broken pipe instead of the 422); nothing is stored either way.
    let dataset = target.dataset(&state).await?;
    tracing::debug!(received_s, bytes = upload.size, "upload received");
    let (status, view) = ingest_to(&state, upload, request, dataset).await?;
    Ok((status, AppJson(view)))
}

/// Enqueues the `adapt` job of a new recording of `dataset`, when the dataset wants one and
/// has a model to adapt.
async fn start_adaptation(
    state: &AppState,
    dataset: &crate::store::datasets::Dataset,
    recording_id: &str,
) -> Result<Option<String>, ApiError> {
    use crate::store::models::{newest_model_id, ModelKind};
    if !dataset.row.auto_adapt
        || newest_model_id(&state.db, ModelKind::Segmentation, &dataset.row.id)
            .await?
            .is_none()
    {
        return Ok(None);
    }
    let mut job = crate::store::jobs::NewJob::new(
        crate::jobs::adapt::ADAPT,
        serde_json::json!({ "recording_id": recording_id }),
    );
    job.dataset_id = Some(dataset.row.id.clone());
    let record = state
        .queue
        .enqueue(job)
        .await
        .map_err(|e| ApiError::internal("adapt-enqueue", e))?;
    tracing::info!(recording = recording_id, dataset = %dataset.row.id, job = %record.id, "adaptation started");
    Ok(Some(record.id))
}

/// How a body is to be read, as `POST /v1/recordings` is told: its format, the bag options of
/// its query, and its file name.
#[derive(Debug, Clone)]
pub struct IngestRequest {
    pub format: UploadFormat,
    pub options: BagOptions,
    pub file_name: Option<String>,
}

/// Ingests a received body exactly as `POST /v1/recordings` does: checks its magic bytes,
/// answers 200 with the stored recording for a body seen before, else unpacks (or reads the
/// bag), validates and stores it (201).
pub async fn ingest(
    state: &AppState,
    upload: ReceivedUpload,
    request: IngestRequest,
) -> Result<(StatusCode, RecordingView), ApiError> {
    let started = std::time::Instant::now();
    let format = request.format;
    let bag_upload = BagUpload {
        options: BagOptions {
            max_frames: Some(state.ingest.max_entries),
            ..request.options
        },
        file_name: request.file_name,
    };
    let archive_path = upload.file.path().to_path_buf();
    blocking({
        let archive_path = archive_path.clone();
        let shown = bag_upload.shown_name();
        move || check_magic(&archive_path, format, shown)
    })
    .await?;
    if let Some(existing) = store::find_by_archive(&state.db, &upload.sha256).await? {
        return Ok((StatusCode::OK, RecordingView::from_row(existing)?));
    }
    let (unpacked, bundle, bag) = blocking({
        let state = state.clone();
        move || unpack_and_validate(&archive_path, format, &bag_upload, &state)
    })
    .await?;
    let validated_s = started.elapsed().as_secs_f64();
    let new = new_recording(&upload, format, &bundle, bag.as_ref())?;
    let outcome = store::store(
        &state.db,
        &state.blobs,
        &state.blob_lock,
        upload.file,
        &bundle.root,
        bundle.files,
        new,
    )
    .await?;
    // The unpacked folder (files already moved into blobs are gone from it) is removed here.
    drop(unpacked);
    match outcome {
        StoreOutcome::Created(row) => {
            tracing::info!(
                id = %row.id,
                clips = row.clips,
                frames = row.frames,
                bytes = row.archive_size,
                validated_s,
                stored_s = started.elapsed().as_secs_f64() - validated_s,
                "recording stored"
            );
            Ok((StatusCode::CREATED, RecordingView::from_row(row)?))
        }
        StoreOutcome::Existing(row) => Ok((StatusCode::OK, RecordingView::from_row(row)?)),
    }
}

/// Page size of listings when `limit` is absent, and its maximum.
pub const DEFAULT_PAGE: u32 = 50;
pub const MAX_PAGE: u32 = 500;

/// `?limit=&cursor=` of listings; `cursor` is the `next` of the previous page.
#[derive(Debug, Deserialize)]
pub struct PageQuery {
    pub limit: Option<u32>,
    pub cursor: Option<String>,
}

impl PageQuery {
    /// The position after which the page starts, and its size.
    pub fn bounds(&self) -> Result<(i64, u32), ApiError> {
        let limit = self.limit.unwrap_or(DEFAULT_PAGE);
        if !(1..=MAX_PAGE).contains(&limit) {
            return Err(ApiError::BadRequest {
                slug: "invalid-query",
                detail: format!("limit must be in 1..={MAX_PAGE}"),
                location: Location::field("limit"),
            });
        }
        let after = match &self.cursor {
            None => 0,
            Some(cursor) => cursor
                .parse::<i64>()
                .ok()
                .filter(|c| *c >= 0)
                .ok_or_else(|| ApiError::BadRequest {
                    slug: "invalid-query",
                    detail: format!("cursor {cursor:?} is not one this service handed out"),
                    location: Location::field("cursor"),
                })?,
        };
        Ok((after, limit))
    }
}

/// A page of a listing; `next` is the cursor of the following page, absent on the last.
#[derive(Debug, Serialize, Deserialize)]
pub struct Page<T> {
    pub items: Vec<T>,
    pub next: Option<String>,
}

impl<T> Page<T> {
    /// A stored page as served: its cursor is the next page's `seq`, as text.
    pub fn from_store(page: SeqPage<T>) -> Self {
        Self {
            items: page.rows,
            next: page.next_seq.map(|seq| seq.to_string()),
        }
    }
}

async fn list(
    _: Authorized<Read>,
    State(state): State<AppState>,
    AppQuery(query): AppQuery<PageQuery>,
) -> Result<AppJson<Page<RecordingView>>, ApiError> {
    let (after, limit) = query.bounds()?;
    let page = Page::from_store(store::list(&state.db, after, limit).await?);
    let mut items = page
        .items
        .into_iter()
        .map(RecordingView::from_row)
        .collect::<Result<Vec<_>, _>>()?;
    with_class_shares(&state, &mut items).await?;
    Ok(AppJson(Page {
        items,
        next: page.next,
    }))
}

async fn get(
    _: Authorized<Read>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<AppJson<RecordingView>, ApiError> {
    let row = store::get(&state.db, &id)
        .await?
        .ok_or(ApiError::NotFound {
            kind: "recording",
            id,
        })?;
    let mut view = [RecordingView::from_row(row)?];
    with_class_shares(&state, &mut view).await?;
    let [view] = view;
    Ok(AppJson(view))
}

/// Adds the views' class shares, in one query for all of them.
async fn with_class_shares(state: &AppState, views: &mut [RecordingView]) -> Result<(), ApiError> {
    let ids: Vec<String> = views.iter().map(|v| v.id.clone()).collect();
    let mut shares = super::models::class_shares(state, &ids).await?;
    for view in views {
        view.class_shares = shares.remove(&view.id);
    }
    Ok(())
}

async fn delete(
    _: Authorized<Admin>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    match store::delete(&state.db, &state.blobs, &state.blob_lock, &id).await? {
        DeleteOutcome::Deleted => Ok(StatusCode::NO_CONTENT),
        DeleteOutcome::NotFound => Err(ApiError::NotFound {
            kind: "recording",
            id,
        }),
        DeleteOutcome::InUse(datasets) => Err(ApiError::Conflict {
            slug: "recording-in-use",
            detail: format!(
                "recording {id} is used by dataset(s) {}; delete those first",
                datasets.join(", ")
            ),
        }),
    }
}
