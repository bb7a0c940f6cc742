//! `terrasense upload FILE --url URL`: the robot's side of `POST /v1/uploads` (tus 1.0.0).
//! It sends the file in checksummed chunks, resumes from the service's offset after every
//! failure (a dropped link, a restarted service), remembers the upload in a state file so a
//! rerun after a crash resumes too, shows progress on stderr and prints the recording's id.

use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context};
use base64::Engine;
use reqwest::blocking::{Client, Response};
use reqwest::StatusCode;
use sha2::{Digest, Sha256};

#[derive(Debug, clap::Args)]
pub struct UploadArgs {
    /// A bundle archive (.tar, .tar.gz, .tgz, .zip) or a ROS 2 bag (.mcap).
    pub file: PathBuf,
    /// The service, e.g. http://127.0.0.1:8080.
    #[arg(long, env = "TERRASENSE_URL")]
    pub url: String,
    /// A token with the `upload` scope.
    #[arg(long, env = "TERRASENSE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// The body's media type; by default from the file's extension.
    #[arg(long)]
    pub content_type: Option<String>,
    /// The query string `POST /v1/recordings` would take, for a bag: `image_topic=/cam&...`.
    #[arg(long, default_value = "")]
    pub query: String,
    /// Bytes per PATCH: what a dropped link costs at most.
    #[arg(long, default_value_t = 8 << 20)]
    pub chunk_bytes: u64,
    /// Failures in a row before giving up; the wait between tries doubles up to 30 s.
    #[arg(long, default_value_t = 20)]
    pub retries: u32,
    /// Where the upload's URL is remembered between runs (default: under
    /// $XDG_STATE_HOME or ~/.local/state/terrasense/uploads/).
    #[arg(long)]
    pub state_file: Option<PathBuf>,
}

const TUS_VERSION: &str = "1.0.0";

/// The media type of a file by its name, as `POST /v1/recordings` takes them.
fn content_type_of(path: &Path) -> anyhow::Result<&'static str> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let by_suffix = [
        (".tar.gz", "application/gzip"),
        (".tgz", "application/gzip"),
        (".tar", "application/x-tar"),
        (".zip", "application/zip"),
        (".mcap", "application/x-mcap"),
    ];
    by_suffix
        .iter()
        .find(|(suffix, _)| name.ends_with(suffix))
        .map(|(_, t)| *t)
        .ok_or_else(|| {
            anyhow!(
                "{}: cannot tell the media type from the name (.tar, .tar.gz, .tgz, .zip, .mcap); \
                 pass --content-type",
                path.display()
            )
        })
}

/// The service, reached with the tus headers and the bearer token.
struct Tus {
    client: Client,
    base: String,
    token: Option<String>,
}

impl Tus {
    fn request(&self, method: reqwest::Method, url: &str) -> reqwest::blocking::RequestBuilder {
        let mut request = self
            .client
            .request(method, url)
            .header("Tus-Resumable", TUS_VERSION);
        if let Some(token) = &self.token {
            request = request.bearer_auth(token);
        }
        request
    }

    /// An absolute URL for a `Location` the service answered.
    fn absolute(&self, location: &str) -> String {
        if location.starts_with('/') {
            format!("{}{location}", self.base)
        } else {
            location.to_string()
        }
    }

    fn create(
        &self,
        size: u64,
        content_type: &str,
        query: &str,
        file_name: &str,
    ) -> anyhow::Result<String> {
        let b64 = base64::engine::general_purpose::STANDARD;
        let mut metadata = format!(
            "content_type {},filename {}",
            b64.encode(content_type),
            b64.encode(file_name)
        );
        if !query.is_empty() {
            metadata.push_str(&format!(",query {}", b64.encode(query)));
        }
        let url = format!("{}/v1/uploads", self.base);
        let response = self
            .request(reqwest::Method::POST, &url)
            .header("Upload-Length", size)
            .header("Upload-Metadata", metadata)
            .send()
            .with_context(|| format!("POST {url}"))?;
        if response.status() != StatusCode::CREATED {
            bail!("POST {url}: {}", problem_text(response));
        }
        let location = response
            .headers()
            .get("location")
            .and_then(|v| v.to_str().ok())
            .ok_or_else(|| anyhow!("POST {url}: 201 without a Location"))?;
        Ok(self.absolute(location))
    }

    /// The service's offset; `None` when the upload is gone (expired or terminated).
    fn offset(&self, url: &str) -> anyhow::Result<Option<u64>> {
        let response = self
            .request(reqwest::Method::HEAD, url)
            .send()
            .with_context(|| format!("HEAD {url}"))?;
        match response.status() {
            StatusCode::OK => header_u64(&response, "upload-offset").map(Some),
            StatusCode::NOT_FOUND | StatusCode::GONE => Ok(None),
            status => bail!("HEAD {url}: {status}"),
        }
    }

    /// One PATCH of `chunk` at `offset`, with its SHA-256.
    fn patch(&self, url: &str, offset: u64, chunk: Vec<u8>) -> reqwest::Result<Response> {
        let digest = base64::engine::general_purpose::STANDARD.encode(Sha256::digest(&chunk));
        self.request(reqwest::Method::PATCH, url)
            .header("Content-Type", "application/offset+octet-stream")
            .header("Upload-Offset", offset)
            .header("Upload-Checksum", format!("sha256 {digest}"))
            .body(chunk)
            .send()
    }

    fn status(&self, url: &str) -> anyhow::Result<serde_json::Value> {
        let response = self
            .request(reqwest::Method::GET, url)
            .send()
            .with_context(|| format!("GET {url}"))?;
        if !response.status().is_success() {
            bail!("GET {url}: {}", problem_text(response));
        }
        Ok(response.json()?)
    }
}

fn header_u64(response: &Response, name: &str) -> anyhow::Result<u64> {
    response
        .headers()
        .get(name)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| anyhow!("{} without a valid {name}", response.status()))
}

/// A refusal as one line: the problem's detail when the body is one.
fn problem_text(response: Response) -> String {
    let status = response.status();
    let text = response.text().unwrap_or_default();
    match serde_json::from_str::<serde_json::Value>(&text) {
        Ok(p) if p["detail"].is_string() => {
            format!("{status}: {}", p["detail"].as_str().unwrap_or(""))
        }
        _ => format!("{status}: {text}"),
    }
}

/// The file that remembers which upload carries FILE to URL: keyed by both and by the file's
/// size and modification time, so a changed file starts a new upload.
fn default_state_file(url: &str, file: &Path) -> anyhow::Result<Option<PathBuf>> {
    let dir = match (std::env::var_os("XDG_STATE_HOME"), std::env::var_os("HOME")) {
        (Some(state), _) => PathBuf::from(state),
        (None, Some(home)) => PathBuf::from(home).join(".local/state"),
        (None, None) => return Ok(None),
    };
    let meta = std::fs::metadata(file).with_context(|| file.display().to_string())?;
    let modified = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    let absolute = std::fs::canonicalize(file).unwrap_or_else(|_| file.to_path_buf());
    let key = Sha256::digest(format!(
        "{url}\n{}\n{}\n{modified}",
        absolute.display(),
        meta.len()
    ));
    Ok(Some(
        dir.join("terrasense/uploads")
            .join(format!("{}.url", &hex::encode(key)[..32])),
    ))
}

/// Sleeps before the `failures`-th retry: 0.25 s doubling to at most 30 s.
fn back_off(failures: u32) {
    let wait = Duration::from_millis(250)
        .saturating_mul(1 << failures.min(7))
        .min(Duration::from_secs(30));
    std::thread::sleep(wait);
}

/// Progress on stderr, at most once a second and at the end.
struct Progress {
    size: u64,
    started: Instant,
    start_offset: u64,
    last: Option<Instant>,
}

impl Progress {
    fn show(&mut self, offset: u64) {
        let now = Instant::now();
        if offset < self.size && self.last.is_some_and(|t| now - t < Duration::from_secs(1)) {
            return;
        }
        self.last = Some(now);
        let mib = |b: u64| b as f64 / f64::from(1 << 20);
        let rate = mib(offset - self.start_offset) / self.started.elapsed().as_secs_f64().max(1e-3);
        eprintln!(
            "upload: {:.1} / {:.1} MiB ({:.0} %), {rate:.1} MiB/s",
            mib(offset),
            mib(self.size),
            100.0 * offset as f64 / self.size.max(1) as f64
        );
    }
}

/// Uploads FILE and waits for its ingest; returns `GET /v1/uploads/{id}`'s final answer
/// (stored or rejected).
pub(super) fn send(args: &UploadArgs) -> anyhow::Result<serde_json::Value> {
    let file_name = args
        .file
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let content_type = match &args.content_type {
        Some(t) => t.clone(),
        None => content_type_of(&args.file)?.to_string(),
    };
    let size = std::fs::metadata(&args.file)
        .with_context(|| args.file.display().to_string())?
        .len();
    if size == 0 {
        bail!("{}: the file is empty", args.file.display());
    }
    if args.chunk_bytes == 0 {
        bail!("--chunk-bytes must be positive");
    }
    let tus = Tus {
        client: Client::builder()
            .connect_timeout(Duration::from_secs(10))
            .timeout(Duration::from_secs(600))
            .build()?,
        base: args.url.trim_end_matches('/').to_string(),
        token: args.token.clone(),
    };
    let state_file = match &args.state_file {
        Some(p) => Some(p.clone()),
        None => default_state_file(&tus.base, &args.file)?,
    };
    let (url, mut offset) = resume_or_create(
        &tus,
        state_file.as_deref(),
        size,
        &content_type,
        &args.query,
        &file_name,
    )?;
    let mut file =
        std::fs::File::open(&args.file).with_context(|| args.file.display().to_string())?;
    let mut progress = Progress {
        size,
        started: Instant::now(),
        start_offset: offset,
        last: None,
    };
    progress.show(offset);
    let mut failures = 0u32;
    while offset < size {
        let chunk = read_chunk(&mut file, offset, args.chunk_bytes.min(size - offset))
            .with_context(|| args.file.display().to_string())?;
        match tus.patch(&url, offset, chunk) {
            Ok(r) if r.status() == StatusCode::NO_CONTENT => {
                offset = header_u64(&r, "upload-offset")?;
                failures = 0;
                progress.show(offset);
                continue;
            }
            Ok(r) if !retryable(r.status()) => bail!("PATCH {url}: {}", problem_text(r)),
            Ok(r) => eprintln!("upload: PATCH {url}: {}; resuming", problem_text(r)),
            Err(e) => eprintln!("upload: PATCH {url}: {e}; resuming"),
        }
        failures += 1;
        if failures > args.retries {
            bail!(
                "gave up after {} failures in a row at byte {offset} of {size}; rerun to resume",
                failures
            );
        }
        back_off(failures);
        match tus.offset(&url) {
            Ok(Some(o)) => offset = o,
            Ok(None) => {
                forget(state_file.as_deref());
                bail!("the service no longer has upload {url} (expired or terminated); rerun to start again");
            }
            Err(e) => eprintln!("upload: {e:#}; retrying"),
        }
    }
    let outcome = wait_for_outcome(&tus, &url)?;
    forget(state_file.as_deref());
    Ok(outcome)
}

pub fn run(args: UploadArgs) -> anyhow::Result<()> {
    let outcome = send(&args)?;
    match outcome["status"].as_str() {
        Some("stored") => {
            let id = outcome["recording"]["id"].as_str().unwrap_or_default();
            eprintln!("upload: stored as recording {id}");
            println!("{id}");
            Ok(())
        }
        _ => bail!(
            "the service rejected {}: {}",
            args.file.display(),
            outcome["problem"]["detail"].as_str().unwrap_or("no detail")
        ),
    }
}

/// A status worth another try: the link, the service or a concurrent PATCH, not the request.
fn retryable(status: StatusCode) -> bool {
    (status.is_server_error() && status != StatusCode::INSUFFICIENT_STORAGE)
        || matches!(status.as_u16(), 408 | 409 | 423 | 429 | 460)
}

/// The remembered upload when the service still has it, else a new one (remembered).
fn resume_or_create(
    tus: &Tus,
    state_file: Option<&Path>,
    size: u64,
    content_type: &str,
    query: &str,
    file_name: &str,
) -> anyhow::Result<(String, u64)> {
    if let Some(url) = state_file.and_then(|p| std::fs::read_to_string(p).ok()) {
        let url = url.trim().to_string();
        if let Some(offset) = tus.offset(&url)? {
            eprintln!("upload: resuming {url} at byte {offset}");
            return Ok((url, offset));
        }
    }
    let url = tus.create(size, content_type, query, file_name)?;
    if let Some(path) = state_file {
        let saved = path
            .parent()
            .map_or(Ok(()), std::fs::create_dir_all)
            .and_then(|()| std::fs::write(path, &url));
        if let Err(e) = saved {
            eprintln!(
                "upload: cannot remember the upload in {}: {e}",
                path.display()
            );
        }
    }
    eprintln!("upload: created {url}");
    Ok((url, 0))
}

fn forget(state_file: Option<&Path>) {
    if let Some(path) = state_file {
        let _ = std::fs::remove_file(path);
    }
}

fn read_chunk(file: &mut std::fs::File, offset: u64, len: u64) -> std::io::Result<Vec<u8>> {
    file.seek(SeekFrom::Start(offset))?;
    let mut chunk = Vec::with_capacity(len as usize);
    file.take(len).read_to_end(&mut chunk)?;
    Ok(chunk)
}

/// Polls `GET` until the ingest of the complete body has an outcome.
fn wait_for_outcome(tus: &Tus, url: &str) -> anyhow::Result<serde_json::Value> {
    let mut told = false;
    let mut failures = 0u32;
    loop {
        match tus.status(url) {
            Ok(v) if v["status"] != "receiving" => return Ok(v),
            Ok(_) if !told => {
                eprintln!("upload: all bytes sent; the service is ingesting");
                told = true;
            }
            Ok(_) => {}
            Err(e) if failures < 20 => {
                failures += 1;
                eprintln!("upload: {e:#}; retrying");
            }
            Err(e) => return Err(e),
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn media_types_come_from_the_name() {
        assert_eq!(
            content_type_of(Path::new("a/drive.TAR.GZ")).unwrap(),
            "application/gzip"
        );
        assert_eq!(
            content_type_of(Path::new("drive.tar")).unwrap(),
            "application/x-tar"
        );
        assert_eq!(
            content_type_of(Path::new("b.mcap")).unwrap(),
            "application/x-mcap"
        );
        assert!(content_type_of(Path::new("drive.bin")).is_err());
    }

    #[test]
    fn link_failures_are_retried_and_refusals_are_not() {
        for code in [500, 502, 503, 408, 409, 460] {
            assert!(retryable(StatusCode::from_u16(code).unwrap()), "{code}");
        }
        for code in [400, 401, 403, 404, 413, 415, 507] {
            assert!(!retryable(StatusCode::from_u16(code).unwrap()), "{code}");
        }
    }
}
