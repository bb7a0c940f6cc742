//! `terrasense evaluate`: gathers the service's outputs, from files or from a running service
//! over HTTP, and scores them against a ground-truth folder with `terrasense::evaluate`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use terrasense::evaluate::ground_truth::{decode_grey_png, read_grey_png};
use terrasense::evaluate::report::{
    score_clips, score_masks, score_predicted_map, score_route_answer, score_weak_labels,
};
use terrasense::evaluate::{Assignment, GreyImage, MaskSource, Report, RouteAnswer, Truth};
use terrasense::planning::{ClassGrid, CostTable, GridGeoref};

#[derive(Debug, clap::Args)]
pub struct EvaluateArgs {
    /// The ground-truth folder written by `terrasense simulate` (DIR/gt).
    #[arg(long)]
    pub gt: PathBuf,
    /// A running service to fetch results from (with --token and the ids below).
    #[arg(long, env = "TERRASENSE_URL")]
    pub url: Option<String>,
    #[arg(long, env = "TERRASENSE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    #[arg(long)]
    pub clustering_id: Option<String>,
    #[arg(long)]
    pub segmentation_model_id: Option<String>,
    #[arg(long)]
    pub map_id: Option<String>,
    /// The recording the gt folder belongs to (needed for masks over HTTP, and to pick clips
    /// when the assignments hold several recordings).
    #[arg(long)]
    pub recording_id: Option<String>,
    /// Match clusters to classes on another drive's ground truth (the training drive), e.g.
    /// to score masks of a held-out drive whose clips were never clustered.
    #[arg(long, requires = "matching_recording_id")]
    pub matching_gt: Option<PathBuf>,
    /// The recording of `--matching-gt` among the assignments.
    #[arg(long, requires = "matching_gt")]
    pub matching_recording_id: Option<String>,
    /// The contract's assignments array as a file.
    #[arg(long)]
    pub assignments: Option<PathBuf>,
    /// Predicted masks as `NNNNNN.png` (frame index) in a folder.
    #[arg(long)]
    pub masks_dir: Option<PathBuf>,
    /// Weak (path) label masks as `NNNNNN.png` in a folder, 255 where unlabelled.
    #[arg(long)]
    pub weak_labels_dir: Option<PathBuf>,
    /// The contract's `GET /v1/maps/{id}` JSON (with --map-png).
    #[arg(long, requires = "map_png")]
    pub map_json: Option<PathBuf>,
    #[arg(long, requires = "map_json")]
    pub map_png: Option<PathBuf>,
    /// The contract's `POST /v1/routes` answer (with --route-costs).
    #[arg(long, requires = "route_costs")]
    pub route_json: Option<PathBuf>,
    /// Ground-truth class costs, inline JSON or a file: keys are class names or indices of the
    /// ground truth and "unknown", values costs or null, e.g. '{"asphalt": 1, "grass": 5}'.
    #[arg(long)]
    pub route_costs: Option<String>,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(args: EvaluateArgs) -> anyhow::Result<()> {
    let gt = Truth::load(&args.gt).context("reading the ground truth")?;
    let service = match &args.url {
        Some(url) => Some(Service::new(url, args.token.as_deref())?),
        None => None,
    };
    let mut report = Report {
        gt: args.gt.display().to_string(),
        classes: gt.classes().to_vec(),
        ..Report::default()
    };

    let assignments = load_assignments(&args, service.as_ref())?;
    if let Some(assignments) = &assignments {
        let clips = match (&args.matching_gt, &args.matching_recording_id) {
            (Some(dir), Some(recording)) => {
                let matching_gt = Truth::load(dir).context("reading the matching ground truth")?;
                score_clips(&matching_gt, assignments, Some(recording))?
            }
            _ => score_clips(&gt, assignments, args.recording_id.as_deref())?,
        };
        report.clips = Some(clips);
    }
    let matching = report.clips.as_ref().map(|c| c.all.matching.clone());
    let need_matching = args.masks_dir.is_some()
        || args.weak_labels_dir.is_some()
        || args.segmentation_model_id.is_some()
        || args.map_json.is_some()
        || args.map_id.is_some();
    if need_matching && matching.is_none() {
        bail!("masks and maps are scored through the clip matching: give --assignments or --clustering-id");
    }

    if let Some(matching) = &matching {
        if let Some(dir) = &args.masks_dir {
            let scores = score_masks(&gt, matching, &mut DirMasks(dir.clone()))?;
            report.masks = Some(scores);
        } else if let (Some(service), Some(model)) = (&service, &args.segmentation_model_id) {
            let recording = args
                .recording_id
                .as_deref()
                .or(report
                    .clips
                    .as_ref()
                    .and_then(|c| c.recording_id.as_deref()))
                .context("--recording-id is needed to fetch masks")?;
            let mut source = ServiceMasks {
                service,
                model,
                recording,
            };
            let scores = score_masks(&gt, matching, &mut source)?;
            report.masks = Some(scores);
        }
        if let Some(dir) = &args.weak_labels_dir {
            let scores = score_weak_labels(&gt, matching, &mut DirMasks(dir.clone()))?;
            report.weak_labels = Some(scores);
        }
        if let Some(map) = load_map(&args, service.as_ref())? {
            report.map = Some(score_predicted_map(&gt, &map, matching));
        }
    }

    if let Some(route_path) = &args.route_json {
        let route: RouteAnswer = read_json_file(route_path)?;
        let costs = parse_class_costs(args.route_costs.as_deref().unwrap_or("{}"), &gt)?;
        report.route = Some(score_route_answer(&gt, &route, &costs)?);
    }

    print!("{}", report.to_table());
    if let Some(out) = &args.json {
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(out, text + "\n").with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}

fn load_assignments(
    args: &EvaluateArgs,
    service: Option<&Service>,
) -> anyhow::Result<Option<Vec<Assignment>>> {
    if let Some(path) = &args.assignments {
        return read_json_file(path).map(Some);
    }
    match (service, &args.clustering_id) {
        (Some(service), Some(id)) => service
            .get_json(&format!("/v1/clusterings/{id}/assignments"))
            .map(Some),
        (None, Some(_)) => bail!("--clustering-id needs --url"),
        _ => Ok(None),
    }
}

#[derive(serde::Deserialize)]
struct MapJson {
    resolution: f64,
    origin: [f64; 2],
    width: usize,
    height: usize,
}

fn load_map(args: &EvaluateArgs, service: Option<&Service>) -> anyhow::Result<Option<ClassGrid>> {
    let (meta, png): (MapJson, GreyImage) = match (&args.map_json, &args.map_png) {
        (Some(json), Some(png)) => (read_json_file(json)?, read_grey_png(png)?),
        _ => match (service, &args.map_id) {
            (Some(service), Some(id)) => {
                let meta = service.get_json(&format!("/v1/maps/{id}"))?;
                let bytes = service
                    .get_bytes(&format!("/v1/maps/{id}/classes.png"))?
                    .context("the service has no classes.png for the map")?;
                let png = decode_grey_png(&bytes)
                    .map_err(|e| anyhow::anyhow!("/v1/maps/{id}/classes.png: {e}"))?;
                (meta, png)
            }
            (None, Some(_)) => bail!("--map-id needs --url"),
            _ => return Ok(None),
        },
    };
    if (png.width, png.height) != (meta.width, meta.height) {
        bail!(
            "the map PNG is {} x {} but its JSON says {} x {}",
            png.width,
            png.height,
            meta.width,
            meta.height
        );
    }
    let georef = GridGeoref {
        resolution: meta.resolution,
        origin: meta.origin,
        width: meta.width,
        height: meta.height,
    };
    Ok(Some(ClassGrid::new(georef, png.pixels)?))
}

/// Parses ground-truth class costs (inline JSON, or a file when it is not JSON).
fn parse_class_costs(text: &str, gt: &Truth) -> anyhow::Result<CostTable> {
    let value: serde_json::Value = match serde_json::from_str(text) {
        Ok(v) => v,
        Err(_) => read_json_file(Path::new(text)).context("--route-costs")?,
    };
    let object = value
        .as_object()
        .context("--route-costs must be a JSON object")?;
    let mut entries = Vec::with_capacity(object.len());
    for (key, value) in object {
        let cost = match value {
            serde_json::Value::Null => None,
            v => Some(
                v.as_f64()
                    .with_context(|| format!("--route-costs.{key}: not a number or null"))?,
            ),
        };
        entries.push((key.as_str(), cost));
    }
    let classes = gt.classes();
    Ok(CostTable::from_keys(entries, classes.len(), classes)?)
}

fn read_json_file<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))
}

/// Masks as `NNNNNN.png` files in a folder; a missing file is a missing mask.
struct DirMasks(PathBuf);

impl MaskSource for DirMasks {
    type Error = terrasense::evaluate::TruthError;

    fn mask(&mut self, frame_index: usize) -> Result<Option<GreyImage>, Self::Error> {
        let path = self.0.join(format!("{frame_index:06}.png"));
        if !path.exists() {
            return Ok(None);
        }
        read_grey_png(&path).map(Some)
    }
}

/// A running service, reached with a bearer token.
struct Service {
    base: String,
    token: Option<String>,
    client: reqwest::blocking::Client,
}

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct FetchError(String);

/// 429s waited out per request before it fails.
const MAX_RATE_LIMIT_WAITS: usize = 60;

/// The wait a 429 asks for: its `Retry-After` in seconds, 1 s when absent or unreadable.
fn retry_after(response: &reqwest::blocking::Response) -> std::time::Duration {
    let seconds = response
        .headers()
        .get(reqwest::header::RETRY_AFTER)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        .unwrap_or(1);
    std::time::Duration::from_secs(seconds.clamp(1, 60))
}

impl Service {
    fn new(url: &str, token: Option<&str>) -> anyhow::Result<Self> {
        let client = reqwest::blocking::Client::builder()
            .timeout(std::time::Duration::from_secs(120))
            .build()?;
        Ok(Self {
            base: url.trim_end_matches('/').to_string(),
            token: token.map(str::to_string),
            client,
        })
    }

    /// GET a path; `Ok(None)` on 404, an error naming the path and status otherwise. A 429 of
    /// the service's per-token rate limit is waited out as its `Retry-After` says (a recording
    /// scored frame by frame asks for masks faster than the default budget allows).
    fn get(&self, path: &str) -> Result<Option<bytes::Bytes>, FetchError> {
        let url = format!("{}{path}", self.base);
        let mut waits = 0;
        loop {
            let mut request = self.client.get(&url);
            if let Some(token) = &self.token {
                request = request.bearer_auth(token);
            }
            let response = request
                .send()
                .map_err(|e| FetchError(format!("GET {url}: {e}")))?;
            let status = response.status();
            if status == reqwest::StatusCode::NOT_FOUND {
                return Ok(None);
            }
            if status == reqwest::StatusCode::TOO_MANY_REQUESTS && waits < MAX_RATE_LIMIT_WAITS {
                waits += 1;
                std::thread::sleep(retry_after(&response));
                continue;
            }
            let body = response
                .bytes()
                .map_err(|e| FetchError(format!("GET {url}: {e}")))?;
            if !status.is_success() {
                let detail = String::from_utf8_lossy(&body[..body.len().min(500)]).into_owned();
                return Err(FetchError(format!("GET {url}: {status}: {detail}")));
            }
            return Ok(Some(body));
        }
    }

    fn get_bytes(&self, path: &str) -> anyhow::Result<Option<bytes::Bytes>> {
        Ok(self.get(path)?)
    }

    fn get_json<T: serde::de::DeserializeOwned>(&self, path: &str) -> anyhow::Result<T> {
        let body = self
            .get(path)?
            .with_context(|| format!("GET {path}: 404 not found"))?;
        serde_json::from_slice(&body).with_context(|| format!("GET {path}: not the expected JSON"))
    }
}

/// Masks fetched from `GET /v1/segmentation-models/{id}/masks`.
struct ServiceMasks<'a> {
    service: &'a Service,
    model: &'a str,
    recording: &'a str,
}

impl MaskSource for ServiceMasks<'_> {
    type Error = FetchError;

    fn mask(&mut self, frame_index: usize) -> Result<Option<GreyImage>, Self::Error> {
        let path = format!(
            "/v1/segmentation-models/{}/masks?recording_id={}&frame_index={frame_index}",
            self.model, self.recording
        );
        match self.service.get(&path)? {
            None => Ok(None),
            Some(bytes) => decode_grey_png(&bytes)
                .map(Some)
                .map_err(|e| FetchError(format!("{path}: {e}"))),
        }
    }
}
