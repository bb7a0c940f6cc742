//! `/v1/uploads`: resumable uploads, tus 1.0.0 with the creation, termination and checksum
//! (`sha256`) extensions. A robot that loses its link resumes where the service's durable
//! offset stands instead of from zero. When the last byte arrives the body is ingested by
//! [`recordings::ingest`], exactly as `POST /v1/recordings` would, and `GET` answers the
//! outcome. The rows and bodies are in [`crate::store::uploads`].

use std::collections::HashSet;
use std::sync::{Arc, Mutex};

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, Method, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::on;
use base64::Engine;
use futures::StreamExt;
use serde::Serialize;
use sha2::{Digest, Sha256};
use tokio::io::{AsyncSeekExt, AsyncWriteExt};

use super::auth::{Authorized, Upload};
use super::limits::Compute;
use super::recordings::{self, IngestRequest, ReceivedUpload, UploadFormat, UploadTarget};
use super::{ApiError, AppJson, BodyKind, Location, RouteSpec};
use crate::recording::bag::BagOptions;
use crate::service::AppState;
use crate::store::uploads::{
    self as store, DeleteOutcome, NewUpload, Upload as StoredUpload, UploadFiles, UploadId,
    UploadStatus,
};

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::OPTIONS,
        path: "/v1/uploads",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, discover).layer(axum::middleware::map_response(tus_resumable)),
    },
    RouteSpec {
        method: Method::POST,
        path: "/v1/uploads",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, create).layer(axum::middleware::map_response(tus_resumable)),
    },
    RouteSpec {
        method: Method::HEAD,
        path: "/v1/uploads/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, head).layer(axum::middleware::map_response(tus_resumable)),
    },
    RouteSpec {
        method: Method::PATCH,
        path: "/v1/uploads/{id}",
        body: BodyKind::Upload,
        compute: Compute::Light,
        handler: |f| on(f, patch).layer(axum::middleware::map_response(tus_resumable)),
    },
    RouteSpec {
        method: Method::DELETE,
        path: "/v1/uploads/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, terminate).layer(axum::middleware::map_response(tus_resumable)),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/uploads/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, get),
    },
];

/// The one protocol version spoken.
pub const TUS_VERSION: &str = "1.0.0";
pub const TUS_EXTENSIONS: &str = "creation,termination,checksum";
/// The media type of a PATCH body.
pub const OFFSET_OCTET_STREAM: &str = "application/offset+octet-stream";

static TUS_RESUMABLE: HeaderName = HeaderName::from_static("tus-resumable");
static TUS_VERSION_H: HeaderName = HeaderName::from_static("tus-version");
static TUS_EXTENSION: HeaderName = HeaderName::from_static("tus-extension");
static TUS_MAX_SIZE: HeaderName = HeaderName::from_static("tus-max-size");
static TUS_CHECKSUM_ALGORITHM: HeaderName = HeaderName::from_static("tus-checksum-algorithm");
static UPLOAD_OFFSET: HeaderName = HeaderName::from_static("upload-offset");
static UPLOAD_LENGTH: HeaderName = HeaderName::from_static("upload-length");
static UPLOAD_DEFER_LENGTH: HeaderName = HeaderName::from_static("upload-defer-length");
static UPLOAD_METADATA: HeaderName = HeaderName::from_static("upload-metadata");
static UPLOAD_CHECKSUM: HeaderName = HeaderName::from_static("upload-checksum");

/// Every tus response says which version it speaks, errors included; a 412 also says which
/// versions it would have spoken.
async fn tus_resumable(mut response: Response) -> Response {
    let precondition_failed = response.status() == StatusCode::PRECONDITION_FAILED;
    let headers = response.headers_mut();
    headers.insert(TUS_RESUMABLE.clone(), HeaderValue::from_static(TUS_VERSION));
    if precondition_failed {
        headers.insert(TUS_VERSION_H.clone(), HeaderValue::from_static(TUS_VERSION));
    }
    response
}

/// The uploads a PATCH is writing now: a second PATCH of the same upload is a 409 instead of
/// two writers on one file.
#[derive(Debug, Default)]
pub struct InFlight(Mutex<HashSet<UploadId>>);

/// Held while a PATCH writes; the upload is free again when it drops.
struct Writing {
    in_flight: Arc<InFlight>,
    id: UploadId,
}

impl InFlight {
    fn claim(self: &Arc<Self>, id: &UploadId) -> Option<Writing> {
        let mut set = self.0.lock().unwrap_or_else(|e| e.into_inner());
        set.insert(id.clone()).then(|| Writing {
            in_flight: self.clone(),
            id: id.clone(),
        })
    }
}

impl Drop for Writing {
    fn drop(&mut self) {
        let mut set = self.in_flight.0.lock().unwrap_or_else(|e| e.into_inner());
        set.remove(&self.id);
    }
}

fn header_str<'a>(headers: &'a HeaderMap, name: &HeaderName) -> Option<&'a str> {
    headers.get(name).and_then(|v| v.to_str().ok())
}

/// A 400 naming the header at fault.
fn bad_header(name: &HeaderName, detail: impl Into<String>) -> ApiError {
    ApiError::BadRequest {
        slug: "invalid-header",
        detail: detail.into(),
        location: Location::field(name.as_str()),
    }
}

/// tus: a request of another (or no) protocol version is a 412.
fn check_version(headers: &HeaderMap) -> Result<(), ApiError> {
    match header_str(headers, &TUS_RESUMABLE) {
        Some(TUS_VERSION) => Ok(()),
        Some(other) => Err(ApiError::PreconditionFailed {
            detail: format!(
                "Tus-Resumable {other:?} is not supported; this service speaks {TUS_VERSION}"
            ),
        }),
        None => Err(ApiError::PreconditionFailed {
            detail: format!("the Tus-Resumable: {TUS_VERSION} header is required"),
        }),
    }
}

/// A byte count header: digits only (tus forbids signs and spaces).
fn byte_header(headers: &HeaderMap, name: &HeaderName) -> Result<Option<u64>, ApiError> {
    let Some(text) = header_str(headers, name) else {
        return match headers.get(name) {
            Some(_) => Err(bad_header(name, format!("{name} is not ASCII"))),
            None => Ok(None),
        };
    };
    let parsed = (!text.is_empty() && text.bytes().all(|b| b.is_ascii_digit()))
        .then(|| text.parse::<u64>().ok())
        .flatten();
    parsed.map(Some).ok_or_else(|| {
        bad_header(
            name,
            format!("{name} must be a non-negative integer, got {text:?}"),
        )
    })
}

/// `Upload-Metadata`: comma-separated `key base64(value)` pairs (a key may have no value).
fn parse_metadata(text: &str) -> Result<Vec<(String, String)>, ApiError> {
    let b64 = base64::engine::general_purpose::STANDARD;
    text.split(',')
        .map(str::trim)
        .filter(|pair| !pair.is_empty())
        .map(|pair| {
            let (key, value) = pair.split_once(' ').unwrap_or((pair, ""));
            let bytes = b64.decode(value.trim()).map_err(|e| {
                bad_header(
                    &UPLOAD_METADATA,
                    format!("Upload-Metadata {key:?}: not base64: {e}"),
                )
            })?;
            let value = String::from_utf8(bytes).map_err(|_| {
                bad_header(
                    &UPLOAD_METADATA,
                    format!("Upload-Metadata {key:?}: not UTF-8"),
                )
            })?;
            Ok((key.to_string(), value))
        })
        .collect()
}

/// What a stored query string asks (the bag options, the target dataset), parsed as
/// `POST /v1/recordings` parses its own.
fn parse_query<T: serde::de::DeserializeOwned>(query: &str) -> Result<T, ApiError> {
    let uri: axum::http::Uri = format!("/?{query}")
        .parse()
        .map_err(|e| bad_header(&UPLOAD_METADATA, format!("Upload-Metadata query: {e}")))?;
    axum::extract::Query::<T>::try_from_uri(&uri)
        .map(|q| q.0)
        .map_err(|e| ApiError::BadRequest {
            slug: "invalid-query",
            detail: format!("Upload-Metadata query: {}", e.body_text()),
            location: Location::field("query"),
        })
}

/// What an upload's metadata asks of its ingest, checked at creation so a body is never sent
/// only to be refused for its headers.
fn new_upload(headers: &HeaderMap, max_bytes: u64) -> Result<NewUpload, ApiError> {
    if headers.contains_key(&UPLOAD_DEFER_LENGTH) {
        return Err(bad_header(
            &UPLOAD_DEFER_LENGTH,
            "Upload-Defer-Length is not supported: send Upload-Length",
        ));
    }
    let length = byte_header(headers, &UPLOAD_LENGTH)?
        .ok_or_else(|| bad_header(&UPLOAD_LENGTH, "Upload-Length is required"))?;
    if length == 0 {
        return Err(bad_header(&UPLOAD_LENGTH, "Upload-Length must be positive"));
    }
    if length > max_bytes {
        return Err(ApiError::PayloadTooLarge {
            limit_bytes: max_bytes,
        });
    }
    let metadata = match header_str(headers, &UPLOAD_METADATA) {
        Some(text) => parse_metadata(text)?,
        None => Vec::new(),
    };
    let value = |key: &str| {
        metadata
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.clone())
    };
    let content_type = value("content_type").ok_or_else(|| {
        bad_header(
            &UPLOAD_METADATA,
            format!(
                "Upload-Metadata must give content_type: one of {}",
                recordings::ACCEPTED
            ),
        )
    })?;
    if UploadFormat::from_media_type(&content_type).is_none() {
        return Err(ApiError::UnsupportedMediaType {
            detail: format!(
                "Upload-Metadata content_type {content_type:?} is not accepted; use {}",
                recordings::ACCEPTED
            ),
        });
    }
    let query = value("query").unwrap_or_default();
    parse_query::<BagOptions>(&query)?;
    Ok(NewUpload {
        length,
        content_type,
        query,
        file_name: value("filename").filter(|n| !n.is_empty()),
    })
}

/// `OPTIONS /v1/uploads`: what this server speaks (no token needed: it says nothing stored).
async fn discover(State(state): State<AppState>) -> Response {
    let mut headers = HeaderMap::new();
    headers.insert(TUS_VERSION_H.clone(), HeaderValue::from_static(TUS_VERSION));
    headers.insert(
        TUS_EXTENSION.clone(),
        HeaderValue::from_static(TUS_EXTENSIONS),
    );
    headers.insert(
        TUS_CHECKSUM_ALGORITHM.clone(),
        HeaderValue::from_static("sha256"),
    );
    headers.insert(
        TUS_MAX_SIZE.clone(),
        HeaderValue::from(state.ingest.max_upload_bytes),
    );
    (StatusCode::NO_CONTENT, headers).into_response()
}

/// An upload as `GET /v1/uploads/{id}` shows it; the first fields are the contract's.
#[derive(Debug, Clone, Serialize)]
pub struct UploadView {
    /// `receiving` (also while the complete body is being ingested), `stored` or `rejected`.
    pub status: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub offset: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recording: Option<serde_json::Value>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub problem: Option<serde_json::Value>,
    pub id: String,
    pub length: u64,
    /// True while the complete body is being ingested.
    pub ingesting: bool,
}

impl UploadView {
    fn of(upload: &StoredUpload) -> Result<Self, ApiError> {
        let outcome = || -> Result<serde_json::Value, ApiError> {
            let text = upload.outcome_json.as_deref().unwrap_or("null");
            serde_json::from_str(text).map_err(|e| ApiError::internal("upload-outcome", e))
        };
        let (status, offset, recording, problem) = match upload.status {
            UploadStatus::Receiving | UploadStatus::Ingesting => {
                ("receiving", Some(upload.received), None, None)
            }
            UploadStatus::Stored => ("stored", None, Some(outcome()?), None),
            UploadStatus::Rejected => ("rejected", None, None, Some(outcome()?)),
        };
        Ok(Self {
            status,
            offset,
            recording,
            problem,
            id: upload.id.to_string(),
            length: upload.request.length,
            ingesting: upload.status == UploadStatus::Ingesting,
        })
    }
}

fn upload_id(text: &str) -> Result<UploadId, ApiError> {
    UploadId::parse(text).ok_or_else(|| not_found(text))
}

fn not_found(id: &str) -> ApiError {
    ApiError::NotFound {
        kind: "upload",
        id: id.to_string(),
    }
}

async fn find(state: &AppState, id: &str) -> Result<StoredUpload, ApiError> {
    let parsed = upload_id(id)?;
    store::get(&state.db, &parsed)
        .await?
        .ok_or_else(|| not_found(id))
}

/// The headers every answer about an upload carries.
fn offset_headers(upload: &StoredUpload) -> HeaderMap {
    let mut headers = HeaderMap::new();
    headers.insert(UPLOAD_OFFSET.clone(), HeaderValue::from(upload.received));
    headers.insert(
        UPLOAD_LENGTH.clone(),
        HeaderValue::from(upload.request.length),
    );
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    headers
}

/// `POST /v1/uploads`: 201 with `Location: /v1/uploads/{id}`.
async fn create(
    _: Authorized<Upload>,
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    check_version(&headers)?;
    let new = new_upload(&headers, state.ingest.max_upload_bytes)?;
    // An unknown target dataset is refused now, before any byte is sent.
    parse_query::<UploadTarget>(&new.query)?
        .dataset(&state)
        .await?;
    let upload = store::create(&state.db, &state.upload_files, new).await?;
    let location = format!("/v1/uploads/{}", upload.id);
    tracing::info!(id = %upload.id, length = upload.request.length, "upload created");
    let mut out = offset_headers(&upload);
    out.insert(
        header::LOCATION,
        HeaderValue::from_str(&location).map_err(|e| ApiError::internal("upload-location", e))?,
    );
    Ok((StatusCode::CREATED, out, AppJson(UploadView::of(&upload)?)).into_response())
}

/// `HEAD /v1/uploads/{id}`: the durable offset.
async fn head(
    _: Authorized<Upload>,
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    check_version(&headers)?;
    let upload = find(&state, &id).await?;
    Ok((StatusCode::OK, offset_headers(&upload)).into_response())
}

/// `GET /v1/uploads/{id}`: receiving (with the offset), stored (with the recording) or
/// rejected (with the problem).
async fn get(
    _: Authorized<Upload>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<AppJson<UploadView>, ApiError> {
    Ok(AppJson(UploadView::of(&find(&state, &id).await?)?))
}

/// `DELETE /v1/uploads/{id}`: the upload and its partial body are gone (a stored recording
/// stays; an ingest under way is a 409).
async fn terminate(
    _: Authorized<Upload>,
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<StatusCode, ApiError> {
    check_version(&headers)?;
    let parsed = upload_id(&id)?;
    match store::delete(&state.db, &state.upload_files, &parsed).await? {
        DeleteOutcome::Deleted => Ok(StatusCode::NO_CONTENT),
        DeleteOutcome::NotFound => Err(not_found(&id)),
        DeleteOutcome::Ingesting => Err(ApiError::Conflict {
            slug: "upload-ingesting",
            detail: format!("upload {id} is complete and being ingested; it cannot be terminated"),
        }),
    }
}

/// `Upload-Checksum: sha256 <base64 digest>` of a PATCH body.
fn checksum(headers: &HeaderMap) -> Result<Option<[u8; 32]>, ApiError> {
    let Some(value) = headers.get(&UPLOAD_CHECKSUM) else {
        return Ok(None);
    };
    let text = value
        .to_str()
        .map_err(|_| bad_header(&UPLOAD_CHECKSUM, "Upload-Checksum is not ASCII"))?;
    let (algorithm, digest) = text.trim().split_once(' ').unwrap_or((text, ""));
    if !algorithm.eq_ignore_ascii_case("sha256") {
        return Err(ApiError::BadRequest {
            slug: "checksum-algorithm",
            detail: format!("Upload-Checksum algorithm {algorithm:?} is not supported; use sha256"),
            location: Location::field(UPLOAD_CHECKSUM.as_str()),
        });
    }
    base64::engine::general_purpose::STANDARD
        .decode(digest.trim())
        .ok()
        .and_then(|d| <[u8; 32]>::try_from(d).ok())
        .map(Some)
        .ok_or_else(|| {
            bad_header(
                &UPLOAD_CHECKSUM,
                "Upload-Checksum: the digest is not 32 bytes of base64",
            )
        })
}

/// `PATCH /v1/uploads/{id}`: appends the body at `Upload-Offset`; 204 with the new offset.
/// The write runs in its own task, so a client that drops the connection mid-body still
/// has every byte that arrived kept (unless it sent a checksum, which they then fail).
async fn patch(
    _: Authorized<Upload>,
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    check_version(&headers)?;
    let content_type = header_str(&headers, &header::CONTENT_TYPE).unwrap_or("");
    if !content_type.eq_ignore_ascii_case(OFFSET_OCTET_STREAM) {
        return Err(ApiError::UnsupportedMediaType {
            detail: format!("a PATCH body must be {OFFSET_OCTET_STREAM}, got {content_type:?}"),
        });
    }
    let offset = byte_header(&headers, &UPLOAD_OFFSET)?
        .ok_or_else(|| bad_header(&UPLOAD_OFFSET, "Upload-Offset is required"))?;
    let digest = checksum(&headers)?;
    let parsed = upload_id(&id)?;
    // Claimed before the offset is read: the previous PATCH records its offset while it holds
    // the claim, so what is read here is final.
    let writing = claim(&state, &parsed).await?;
    let upload = find(&state, &id).await?;
    if offset != upload.received {
        return Err(ApiError::Conflict {
            slug: "offset-mismatch",
            detail: format!(
                "Upload-Offset is {offset} but upload {id} holds {} bytes: HEAD it and resume from there",
                upload.received
            ),
        });
    }
    if upload.status != UploadStatus::Receiving {
        return match byte_header(&headers, &header::CONTENT_LENGTH)? {
            // A retried last PATCH whose answer was lost: nothing to add.
            Some(0) | None => Ok((StatusCode::NO_CONTENT, offset_headers(&upload)).into_response()),
            _ => Err(ApiError::Conflict {
                slug: "upload-complete",
                detail: format!(
                    "upload {id} already holds all {} bytes",
                    upload.request.length
                ),
            }),
        };
    }
    let remaining = upload.request.length - upload.received;
    if byte_header(&headers, &header::CONTENT_LENGTH)?.is_some_and(|n| n > remaining) {
        return Err(too_long(remaining));
    }
    let task = tokio::spawn(append(state.clone(), upload, body, digest, writing));
    let upload = task
        .await
        .map_err(|e| ApiError::internal("upload-task", e))??;
    Ok((StatusCode::NO_CONTENT, offset_headers(&upload)).into_response())
}

/// How long a PATCH waits for the previous one of its upload to finish recording (a client
/// that resumes right after a dropped link races the dropped request's last update).
const CLAIM_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// The upload's write claim, waited for up to [`CLAIM_WAIT`]; a 409 after it.
async fn claim(state: &AppState, id: &UploadId) -> Result<Writing, ApiError> {
    let started = std::time::Instant::now();
    loop {
        if let Some(writing) = state.uploads_in_flight.claim(id) {
            return Ok(writing);
        }
        if started.elapsed() > CLAIM_WAIT {
            return Err(ApiError::Conflict {
                slug: "upload-busy",
                detail: format!(
                    "another PATCH of upload {id} is still being written; retry after it"
                ),
            });
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
}

fn too_long(remaining: u64) -> ApiError {
    ApiError::PayloadTooLarge {
        limit_bytes: remaining,
    }
}

/// What reading a PATCH body gave.
struct Appended {
    written: u64,
    digest: [u8; 32],
    /// Why the body ended early: the client left, or paused past the body timeout.
    cut: Option<ApiError>,
    /// The body carried more than the upload's remaining bytes.
    overlong: bool,
}

/// Writes the body after the durable prefix; then keeps what the request allows, raises the
/// offset and, with the last byte, ingests.
async fn append(
    state: AppState,
    upload: StoredUpload,
    body: Body,
    expected: Option<[u8; 32]>,
    _writing: Writing,
) -> Result<StoredUpload, ApiError> {
    let path = state.upload_files.path_of(&upload.id);
    let io =
        |e: std::io::Error| ApiError::io("upload-write", &e, format!("{}: {e}", path.display()));
    let opened = tokio::fs::OpenOptions::new().write(true).open(&path).await;
    let mut file = match opened {
        Ok(file) => file,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(lost(&state, &upload).await)
        }
        Err(e) => return Err(io(e)),
    };
    if file.metadata().await.map_err(io)?.len() < upload.received {
        return Err(lost(&state, &upload).await);
    }
    // Bytes past the durable offset are from a PATCH that died before recording them.
    file.set_len(upload.received).await.map_err(io)?;
    file.seek(std::io::SeekFrom::Start(upload.received))
        .await
        .map_err(io)?;
    let remaining = upload.request.length - upload.received;
    let appended = write_body(&state, &mut file, body, remaining)
        .await
        .map_err(io)?;
    let keep = appended.cut.is_none() || expected.is_none();
    let valid = expected.is_none_or(|d| d == appended.digest);
    if appended.overlong || !keep || !valid {
        file.set_len(upload.received).await.map_err(io)?;
        return Err(if appended.overlong {
            too_long(remaining)
        } else if let Some(cut) = appended.cut {
            cut
        } else {
            ApiError::ChecksumMismatch
        });
    }
    file.sync_data().await.map_err(io)?;
    drop(file);
    let to = upload.received + appended.written;
    if !store::advance(&state.db, &upload.id, upload.received, to).await? {
        return Err(ApiError::Conflict {
            slug: "offset-mismatch",
            detail: format!("upload {} moved on while this PATCH was written", upload.id),
        });
    }
    let upload = StoredUpload {
        received: to,
        status: if to == upload.request.length {
            UploadStatus::Ingesting
        } else {
            UploadStatus::Receiving
        },
        ..upload
    };
    // The last byte ingests even when the body broke off after it (a chunked body whose
    // end never came): the upload is complete, whatever the connection did.
    if upload.is_complete() {
        ingest_complete(&state, &upload).await?;
        return Ok(upload);
    }
    match appended.cut {
        Some(cut) => Err(cut),
        None => Ok(upload),
    }
}

/// An upload whose body is missing or shorter than its offset (a data directory restored from
/// a backup, which keeps no partial bodies, or a file removed by hand): it cannot be resumed,
/// so it is removed and the client told to start again.
async fn lost(state: &AppState, upload: &StoredUpload) -> ApiError {
    tracing::warn!(upload = %upload.id, "an upload's partial body is missing; removing the upload");
    if let Err(e) = store::delete(&state.db, &state.upload_files, &upload.id).await {
        tracing::warn!(upload = %upload.id, error = %e, "cannot remove a lost upload");
    }
    ApiError::NotFound {
        kind: "upload (its partial body is gone; create a new one)",
        id: upload.id.to_string(),
    }
}

/// Streams the body into `file`, hashing it, stopping at `remaining` bytes.
async fn write_body(
    state: &AppState,
    file: &mut tokio::fs::File,
    body: Body,
    remaining: u64,
) -> std::io::Result<Appended> {
    let mut writer = tokio::io::BufWriter::with_capacity(1 << 20, file);
    let mut hasher = Sha256::new();
    let mut out = Appended {
        written: 0,
        digest: [0; 32],
        cut: None,
        overlong: false,
    };
    let mut stream = body.into_data_stream();
    while let Some(chunk) = stream.next().await {
        let chunk = match chunk {
            Ok(chunk) => chunk,
            Err(e) => {
                let limit = state.ingest.max_upload_bytes;
                out.cut = Some(recordings::body_error(
                    e,
                    limit,
                    state.ingest.upload_body_timeout,
                ));
                break;
            }
        };
        if out.written + chunk.len() as u64 > remaining {
            out.overlong = true;
            break;
        }
        hasher.update(&chunk);
        writer.write_all(&chunk).await?;
        out.written += chunk.len() as u64;
    }
    writer.flush().await?;
    out.digest = hasher.finalize().into();
    Ok(out)
}

/// Ingests a complete upload and records the outcome; the ingest's own rejection is the
/// upload's outcome, not this request's error.
pub async fn ingest_complete(state: &AppState, upload: &StoredUpload) -> Result<(), ApiError> {
    let outcome = ingest_body(state, upload).await;
    let (status, json) = match &outcome {
        Ok((_, view)) => (UploadStatus::Stored, serde_json::to_string(view)),
        Err(e) => (UploadStatus::Rejected, serde_json::to_string(&e.problem())),
    };
    let json = json.map_err(|e| ApiError::internal("encode", e))?;
    match &outcome {
        Ok((code, view)) => {
            tracing::info!(upload = %upload.id, recording = %view.id, status = code.as_u16(), "upload ingested")
        }
        Err(e) => tracing::info!(upload = %upload.id, error = %e, "upload rejected"),
    }
    store::finish(&state.db, &state.upload_files, &upload.id, status, &json).await?;
    Ok(())
}

async fn ingest_body(
    state: &AppState,
    upload: &StoredUpload,
) -> Result<(StatusCode, recordings::RecordingView), ApiError> {
    let request = IngestRequest {
        format: UploadFormat::from_media_type(&upload.request.content_type).ok_or_else(|| {
            ApiError::internal(
                "upload-format",
                "a stored upload's content type is not accepted",
            )
        })?,
        options: parse_query(&upload.request.query)?,
        file_name: upload.request.file_name.clone(),
    };
    let dataset = parse_query::<UploadTarget>(&upload.request.query)?
        .dataset(state)
        .await?;
    let received = {
        let (files, id, tmp) = (
            state.upload_files.clone(),
            upload.id.clone(),
            state.blobs.tmp_dir(),
        );
        tokio::task::spawn_blocking(move || link_into(&files, &id, &tmp))
            .await
            .map_err(|e| ApiError::internal("blocking-task", e))??
    };
    recordings::ingest_to(state, received, request, dataset).await
}

/// The complete body as the ingest takes it: a temp file in this process's temp folder,
/// hashed. A hard link, not a move: the body stays in place until the outcome is recorded,
/// so a crash mid-ingest leaves it for the restarted service to ingest again.
fn link_into(
    files: &UploadFiles,
    id: &UploadId,
    tmp_dir: &std::path::Path,
) -> Result<ReceivedUpload, ApiError> {
    let io = |e: std::io::Error| ApiError::io("upload-read", &e, &e);
    let source = files.path_of(id);
    let link = tmp_dir.join(format!("upload-{id}"));
    let _ = std::fs::remove_file(&link);
    std::fs::hard_link(&source, &link).map_err(io)?;
    let temp_path = tempfile::TempPath::try_from_path(&link).map_err(io)?;
    let sha256 = crate::store::recordings::sha256_of_file(&link)?;
    let file = std::fs::File::open(&link).map_err(io)?;
    let size = file.metadata().map_err(io)?.len();
    Ok(ReceivedUpload {
        file: tempfile::NamedTempFile::from_parts(file, temp_path),
        sha256,
        size,
    })
}

/// Ingests what a crash left complete but not ingested; runs once when the service starts.
pub async fn resume_interrupted(state: AppState) {
    let pending = match store::interrupted_ingests(&state.db).await {
        Ok(pending) => pending,
        Err(e) => {
            tracing::warn!(error = %e, "cannot list interrupted upload ingests");
            return;
        }
    };
    for upload in pending {
        tracing::info!(upload = %upload.id, "ingesting an upload a restart interrupted");
        if let Err(e) = ingest_complete(&state, &upload).await {
            tracing::warn!(upload = %upload.id, error = %e, "resumed upload ingest failed");
        }
    }
}

/// Sweeps expired uploads every quarter of the expiry (at most every ten minutes) until
/// `stop` is cancelled.
pub async fn sweep_periodically(state: AppState, stop: tokio_util::sync::CancellationToken) {
    let expiry = state.ingest.upload_expiry;
    let period = (expiry / 4).clamp(
        std::time::Duration::from_millis(100),
        std::time::Duration::from_secs(600),
    );
    loop {
        match store::sweep_expired(&state.db, &state.upload_files, expiry).await {
            Ok(0) => {}
            Ok(n) => tracing::info!(uploads = n, "expired uploads swept"),
            Err(e) => tracing::warn!(error = %e, "sweeping expired uploads failed"),
        }
        tokio::select! {
            () = stop.cancelled() => return,
            () = tokio::time::sleep(period) => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&str, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.insert(
                HeaderName::from_bytes(k.as_bytes()).unwrap(),
                v.parse().unwrap(),
            );
        }
        h
    }

    #[test]
    fn metadata_pairs_decode_and_keys_may_have_no_value() {
        let got = parse_metadata(
            "content_type YXBwbGljYXRpb24veC10YXI=, flag,query aW1hZ2VfdG9waWM9L2NhbQ==",
        )
        .unwrap();
        assert_eq!(
            got,
            vec![
                ("content_type".into(), "application/x-tar".into()),
                ("flag".into(), String::new()),
                ("query".into(), "image_topic=/cam".into()),
            ]
        );
        assert!(parse_metadata("content_type !!!").is_err());
    }

    #[test]
    fn creation_checks_length_type_and_query_before_any_byte() {
        let meta = "content_type YXBwbGljYXRpb24veC10YXI=";
        let ok = new_upload(
            &headers(&[("upload-length", "10"), ("upload-metadata", meta)]),
            100,
        )
        .unwrap();
        assert_eq!(
            (ok.length, ok.content_type.as_str()),
            (10, "application/x-tar")
        );
        let status =
            |h: &[(&str, &str)]| new_upload(&headers(h), 100).unwrap_err().status().as_u16();
        assert_eq!(status(&[("upload-metadata", meta)]), 400);
        assert_eq!(
            status(&[("upload-length", "-1"), ("upload-metadata", meta)]),
            400
        );
        assert_eq!(
            status(&[("upload-length", "101"), ("upload-metadata", meta)]),
            413
        );
        assert_eq!(status(&[("upload-length", "10")]), 400);
        // text/plain
        assert_eq!(
            status(&[
                ("upload-length", "10"),
                ("upload-metadata", "content_type dGV4dC9wbGFpbg==")
            ]),
            415
        );
        let b64 = base64::engine::general_purpose::STANDARD;
        let bad_query = format!("{meta},query {}", b64.encode("footprint_radius_m=x"));
        assert_eq!(
            status(&[("upload-length", "10"), ("upload-metadata", &bad_query)]),
            400
        );
    }

    #[test]
    fn the_checksum_is_sha256_only() {
        let digest = base64::engine::general_purpose::STANDARD.encode(Sha256::digest(b"abc"));
        let got = checksum(&headers(&[(
            "upload-checksum",
            &format!("sha256 {digest}"),
        )]))
        .unwrap();
        assert_eq!(got, Some(Sha256::digest(b"abc").into()));
        let md5 = checksum(&headers(&[(
            "upload-checksum",
            "md5 kAFQmDzST7DWlj99KOF/cg==",
        )]));
        assert_eq!(md5.unwrap_err().status().as_u16(), 400);
        assert!(checksum(&headers(&[("upload-checksum", "sha256 YWJj")])).is_err());
    }
}
