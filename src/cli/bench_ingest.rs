//! `terrasense bench-ingest` (hidden): ingest throughput of a synthetic 10-minute bundle over
//! loopback, and the server's peak RSS while it streams a 1 GiB upload.
//!
//! It writes the bundle (1200 frames of 640×480 JPEG at 2 Hz, 10 min of 44.1 kHz 16-bit mono
//! audio, poses at 30 Hz, like the simulator's drives), starts `terrasense serve` as a child
//! process on a fresh data dir with auth off, and uploads with a minimal HTTP/1.1 client so
//! that only the server is measured. Between runs the recording is deleted, so every run is a
//! full ingest. The 1 GiB upload is a tar of zero-filled padding files and no manifest: it
//! streams, unpacks and is then rejected (422), which measures the streaming part.

use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

#[derive(Debug, clap::Args)]
pub struct BenchIngestArgs {
    /// Length of the synthetic drive, minutes.
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    /// Timed uploads of the bundle; the median is reported.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Size of the big upload, MiB (0 skips it).
    #[arg(long, default_value_t = 1024)]
    pub big_mib: u64,
    /// Port of the child server.
    #[arg(long, default_value_t = 18521)]
    pub port: u16,
    /// Scratch folder (default: a temp dir, removed at the end).
    #[arg(long)]
    pub work_dir: Option<PathBuf>,
    /// Also write the drive as a ROS 2 bag (MCAP) and upload it beside the bundle in every
    /// run, then alone on a fresh server for its peak RSS.
    #[arg(long)]
    pub bag: bool,
    /// Chunk compression of that bag: none, zstd or lz4.
    #[arg(long, default_value = "zstd")]
    pub bag_compression: String,
    /// Also upload the bundle resumably (`POST /v1/uploads`, `terrasense upload` with its
    /// default 8 MiB checksummed chunks) in every run, beside the plain upload.
    #[arg(long)]
    pub tus: bool,
    /// The `terrasense` binary run as the server (default: this one), so that another
    /// build's ingest is measured by the same client and figures.
    #[arg(long)]
    pub server_bin: Option<PathBuf>,
}

const WIDTH: u32 = 640;
const HEIGHT: u32 = 480;
const FRAME_HZ: f64 = 2.0;
const SAMPLE_RATE: u32 = 44_100;
const POSE_HZ: f64 = 30.0;
const START: f64 = 1_700_000_000.0;

fn manifest() -> serde_json::Value {
    serde_json::json!({
        "format": "terrasense-recording/1",
        "robot_id": "bench",
        "audio": { "file": "audio.wav", "start_time": START },
        "frames": { "index": "frames.csv" },
        "poses": { "file": "poses.tum" },
        "camera": {
            "width": WIDTH, "height": HEIGHT,
            "fx": 500.0, "fy": 500.0, "cx": 319.5, "cy": 239.5,
            "base_to_camera": { "translation": [0.3, 0.0, 0.8],
                                "rotation_xyzw": [-0.612372, 0.612372, -0.353553, 0.353553] }
        }
    })
}

/// A ground-like texture: smooth gradients plus seeded noise, so JPEGs come out at a
/// realistic 40–80 KB rather than the few KB of a flat image.
fn frame_jpeg(index: usize) -> anyhow::Result<Vec<u8>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(index as u64);
    let shift = index as u32 * 3;
    let image = image::RgbImage::from_fn(WIDTH, HEIGHT, |x, y| {
        let n: u8 = rng.random_range(0..24);
        let base = ((x + shift) / 4 % 64 + (y / 3) % 64) as u8;
        image::Rgb([base.wrapping_add(n), base / 2 + n, 90u8.wrapping_add(n / 2)])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    image.write_to(&mut out, image::ImageFormat::Jpeg)?;
    Ok(out.into_inner())
}

fn append(builder: &mut tar::Builder<impl Write>, path: &str, bytes: &[u8]) -> anyhow::Result<()> {
    let mut header = tar::Header::new_ustar();
    header.set_size(bytes.len() as u64);
    header.set_mode(0o644);
    builder.append_data(&mut header, path, bytes)?;
    Ok(())
}

/// Writes the synthetic bundle as a tar (JPEG and PCM barely compress, so no gzip).
fn write_bundle(path: &Path, minutes: f64) -> anyhow::Result<u64> {
    let seconds = minutes * 60.0;
    let mut builder = tar::Builder::new(BufWriter::new(std::fs::File::create(path)?));
    append(
        &mut builder,
        "recording.json",
        &serde_json::to_vec_pretty(&manifest())?,
    )?;

    let samples = (seconds * f64::from(SAMPLE_RATE)) as usize;
    let mut wav = std::io::Cursor::new(Vec::with_capacity(samples * 2 + 44));
    {
        let spec = hound::WavSpec {
            channels: 1,
            sample_rate: SAMPLE_RATE,
            bits_per_sample: 16,
            sample_format: hound::SampleFormat::Int,
        };
        let mut writer = hound::WavWriter::new(&mut wav, spec)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for i in 0..samples {
            let tone = (i as f64 * 0.031).sin() * 3000.0;
            writer.write_sample((tone + rng.random_range(-800.0..800.0)) as i16)?;
        }
        writer.finalize()?;
    }
    append(&mut builder, "audio.wav", wav.get_ref())?;

    let frames = (seconds * FRAME_HZ) as usize;
    let jpegs: Vec<Vec<u8>> = (0..frames)
        .into_par_iter()
        .map(frame_jpeg)
        .collect::<anyhow::Result<_>>()?;
    let mut csv = String::from("timestamp,file\n");
    for (k, jpeg) in jpegs.iter().enumerate() {
        let name = format!("frames/{k:06}.jpg");
        csv.push_str(&format!(
            "{:.6},{name}\n",
            START + (k as f64 + 0.5) / FRAME_HZ
        ));
        append(&mut builder, &name, jpeg)?;
    }
    append(&mut builder, "frames.csv", csv.as_bytes())?;

    let mut tum = String::new();
    for k in 0..=(seconds * POSE_HZ) as usize {
        let t = k as f64 / POSE_HZ;
        tum.push_str(&format!("{:.6} {:.4} 0 0 0 0 0 1\n", START + t, 0.5 * t));
    }
    append(&mut builder, "poses.tum", tum.as_bytes())?;
    builder.into_inner()?.flush()?;
    Ok(std::fs::metadata(path)?.len())
}

/// A tar of `mib` MiB of zero-filled padding files (no manifest), produced as a stream.
struct PaddingTar {
    remaining_files: u64,
    file_left: u64,
    buffer: Vec<u8>,
    pos: usize,
}

const PADDING_FILE_MIB: u64 = 256;

impl PaddingTar {
    fn new(mib: u64) -> Self {
        Self {
            remaining_files: mib.div_ceil(PADDING_FILE_MIB),
            file_left: 0,
            buffer: Vec::new(),
            pos: 0,
        }
    }

    fn len(mib: u64) -> u64 {
        let files = mib.div_ceil(PADDING_FILE_MIB);
        files * (512 + (PADDING_FILE_MIB << 20)) + 1024
    }

    fn header(index: u64) -> Vec<u8> {
        let mut header = tar::Header::new_ustar();
        let _ = header.set_path(format!("padding/{index:03}.bin"));
        header.set_size(PADDING_FILE_MIB << 20);
        header.set_mode(0o644);
        header.set_cksum();
        header.as_bytes().to_vec()
    }
}

impl Read for PaddingTar {
    fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
        if self.pos < self.buffer.len() {
            let n = out.len().min(self.buffer.len() - self.pos);
            out[..n].copy_from_slice(&self.buffer[self.pos..self.pos + n]);
            self.pos += n;
            return Ok(n);
        }
        if self.file_left > 0 {
            let n = (out.len() as u64).min(self.file_left) as usize;
            out[..n].fill(0);
            self.file_left -= n as u64;
            return Ok(n);
        }
        if self.remaining_files > 0 {
            self.remaining_files -= 1;
            self.buffer = Self::header(self.remaining_files);
            self.pos = 0;
            self.file_left = PADDING_FILE_MIB << 20;
            return self.read(out);
        }
        if self.buffer.len() != 1024 {
            // The end-of-archive marker: two zero blocks.
            self.buffer = vec![0; 1024];
            self.pos = 0;
            return self.read(out);
        }
        Ok(0)
    }
}

/// One HTTP/1.1 exchange; returns the status and body.
fn http(
    port: u16,
    method: &str,
    path: &str,
    body: Option<(&mut dyn Read, u64)>,
) -> anyhow::Result<(u16, String)> {
    http_typed(port, method, path, body, "application/x-tar")
}

fn http_typed(
    port: u16,
    method: &str,
    path: &str,
    body: Option<(&mut dyn Read, u64)>,
    content_type: &str,
) -> anyhow::Result<(u16, String)> {
    let mut stream = TcpStream::connect(("127.0.0.1", port))?;
    let mut head = format!("{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n");
    if let Some((_, length)) = &body {
        head.push_str(&format!(
            "Content-Type: {content_type}\r\nContent-Length: {length}\r\n"
        ));
    }
    head.push_str("\r\n");
    stream.write_all(head.as_bytes())?;
    if let Some((reader, _)) = body {
        let mut writer = BufWriter::with_capacity(1 << 20, &mut stream);
        std::io::copy(reader, &mut writer)?;
        writer.flush()?;
    }
    let mut reader = BufReader::new(stream);
    let mut status_line = String::new();
    reader.read_line(&mut status_line)?;
    let status = status_line
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .context("no HTTP status line")?;
    let mut rest = String::new();
    reader.read_to_string(&mut rest)?;
    let body = rest
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    Ok((status, body))
}

fn vm_hwm_kib(pid: u32) -> anyhow::Result<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .context("no VmHWM in /proc/<pid>/status")
}

/// CPU seconds process `pid` has used, user and system (fields 14 and 15 of
/// `/proc/PID/stat`, in Linux's fixed USER_HZ of 100 ticks a second). On a loaded box the
/// wall time of an upload depends on what else runs; its CPU time much less.
fn cpu_seconds(pid: u32) -> anyhow::Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    // The command name (field 2) may hold spaces; the fields after it are plain numbers.
    let after_name = stat
        .rsplit_once(')')
        .map(|(_, rest)| rest)
        .context("no command name in /proc/<pid>/stat")?;
    let fields: Vec<&str> = after_name.split_whitespace().collect();
    let ticks = |i: usize| -> anyhow::Result<f64> {
        Ok(fields
            .get(i)
            .context("a short /proc/<pid>/stat")?
            .parse::<u64>()? as f64)
    };
    // Field 3 (the state) is the first after the name, so field n is at n - 3.
    Ok((ticks(14 - 3)? + ticks(15 - 3)?) / 100.0)
}

/// One timed ingest: throughput and the server's CPU seconds for it.
struct Ingest {
    mb_per_s: f64,
    cpu_s: f64,
}

struct Server {
    child: Child,
}

impl Server {
    fn start(bin: &Path, data_dir: &Path, port: u16) -> anyhow::Result<Self> {
        let child = Command::new(bin)
            .args([
                "serve",
                "--auth",
                "off",
                "--workers",
                "0",
                "--device",
                "cpu",
            ])
            .arg("--data-dir")
            .arg(data_dir)
            .arg("--bind")
            .arg(format!("127.0.0.1:{port}"))
            .args(["--max-upload-bytes", &(8u64 << 30).to_string()])
            .env(
                "RUST_LOG",
                std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into()),
            )
            .spawn()?;
        let server = Self { child };
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline {
            if matches!(http(port, "GET", "/readyz", None), Ok((200, _))) {
                return Ok(server);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        bail!("the server did not become ready on port {port}")
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // SIGTERM for a graceful stop; std only sends SIGKILL.
        let _ = Command::new("kill")
            .arg(self.child.id().to_string())
            .status();
        let _ = self.child.wait();
    }
}

const TAR: &str = "application/x-tar";
const MCAP: &str = "application/x-mcap";

/// Uploads `path` to `server`, checks the 201, deletes the recording again.
fn timed_upload(
    server: &Server,
    port: u16,
    path: &Path,
    size: u64,
    content_type: &str,
    run: usize,
    what: &str,
) -> anyhow::Result<Ingest> {
    let mut file = std::fs::File::open(path)?;
    let cpu_before = cpu_seconds(server.pid())?;
    let t = Instant::now();
    let (status, body) = http_typed(
        port,
        "POST",
        "/v1/recordings",
        Some((&mut file, size)),
        content_type,
    )?;
    let seconds = t.elapsed().as_secs_f64();
    let cpu_s = cpu_seconds(server.pid())? - cpu_before;
    anyhow::ensure!(status == 201, "{what} upload answered {status}: {body}");
    let created: serde_json::Value = serde_json::from_str(&body)?;
    let mb = size as f64 / 1e6;
    println!(
        "run {run} {what}: {status} in {seconds:.2} s = {:.1} MB/s, server CPU {cpu_s:.2} s (clips {}, frames {})",
        mb / seconds,
        created["clips"],
        created["frames"]
    );
    let id = created["id"].as_str().context("no id")?;
    let (status, body) = http(port, "DELETE", &format!("/v1/recordings/{id}"), None)?;
    anyhow::ensure!(status == 204, "delete answered {status}: {body}");
    Ok(Ingest {
        mb_per_s: mb / seconds,
        cpu_s,
    })
}

/// The bundle through `terrasense upload`'s client; checks it was stored as a new recording,
/// deletes it again; returns MB/s.
fn timed_tus_upload(
    port: u16,
    path: &Path,
    size: u64,
    run: usize,
    state_dir: &Path,
) -> anyhow::Result<f64> {
    let args = super::upload::UploadArgs {
        file: path.to_path_buf(),
        url: format!("http://127.0.0.1:{port}"),
        token: None,
        content_type: None,
        query: String::new(),
        chunk_bytes: 8 << 20,
        retries: 0,
        state_file: Some(state_dir.join(format!("run-{run}.url"))),
    };
    let t = Instant::now();
    let outcome = super::upload::send(&args)?;
    let seconds = t.elapsed().as_secs_f64();
    anyhow::ensure!(outcome["status"] == "stored", "tus upload: {outcome}");
    let recording = &outcome["recording"];
    let mb = size as f64 / 1e6;
    println!(
        "run {run} bundle over tus: stored in {seconds:.2} s = {:.1} MB/s (clips {}, frames {})",
        mb / seconds,
        recording["clips"],
        recording["frames"]
    );
    let id = recording["id"].as_str().context("no id")?;
    let (status, body) = http(port, "DELETE", &format!("/v1/recordings/{id}"), None)?;
    anyhow::ensure!(status == 204, "delete answered {status}: {body}");
    Ok(mb / seconds)
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

pub fn run(args: BenchIngestArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    let server_bin = match &args.server_bin {
        Some(bin) => bin.clone(),
        None => std::env::current_exe()?,
    };
    let scratch = tempfile::tempdir()?;
    let work = args
        .work_dir
        .clone()
        .unwrap_or_else(|| scratch.path().to_path_buf());
    std::fs::create_dir_all(&work)?;
    let bundle = work.join("bundle.tar");
    let t = Instant::now();
    let size = write_bundle(&bundle, args.minutes)?;
    let mb = size as f64 / 1e6;
    println!(
        "bundle: {:.1} min, {} frames {WIDTH}x{HEIGHT} JPEG, {:.1} MB tar (written in {:.1} s)",
        args.minutes,
        (args.minutes * 60.0 * FRAME_HZ) as usize,
        mb,
        t.elapsed().as_secs_f64()
    );

    let bag = if args.bag {
        let folder = work.join("bundle");
        tar::Archive::new(std::fs::File::open(&bundle)?).unpack(&folder)?;
        let path = work.join("bundle.mcap");
        let t = Instant::now();
        let compression = match args.bag_compression.as_str() {
            "none" => None,
            "zstd" => Some(mcap::Compression::Zstd),
            "lz4" => Some(mcap::Compression::Lz4),
            other => bail!("--bag-compression {other:?}: use none, zstd or lz4"),
        };
        terrasense::recording::bag::export::write_bag_with(&folder, &path, compression)?;
        let size = std::fs::metadata(&path)?.len();
        println!(
            "bag: the same drive as one MCAP file with {} chunks, {:.1} MB (written in {:.1} s)",
            args.bag_compression,
            size as f64 / 1e6,
            t.elapsed().as_secs_f64()
        );
        Some((path, size))
    } else {
        None
    };

    let data = work.join("data-ingest");
    let server = Server::start(&server_bin, &data, args.port)?;
    let idle_kib = vm_hwm_kib(server.pid())?;
    let mut rates = Vec::new();
    let mut bag_rates = Vec::new();
    let (mut cpu, mut bag_cpu) = (Vec::new(), Vec::new());
    let mut tus_rates = Vec::new();
    for run in 1..=args.runs {
        // Alternate which goes first, so neither always meets a warmer cache.
        let bag_first = run % 2 == 0;
        if bag_first {
            if let Some((path, size)) = &bag {
                let ingest = timed_upload(&server, args.port, path, *size, MCAP, run, "bag")?;
                bag_rates.push(ingest.mb_per_s);
                bag_cpu.push(ingest.cpu_s);
            }
            if args.tus {
                tus_rates.push(timed_tus_upload(args.port, &bundle, size, run, &work)?);
            }
        }
        let ingest = timed_upload(&server, args.port, &bundle, size, TAR, run, "bundle")?;
        rates.push(ingest.mb_per_s);
        cpu.push(ingest.cpu_s);
        if !bag_first && args.tus {
            tus_rates.push(timed_tus_upload(args.port, &bundle, size, run, &work)?);
        }
        if !bag_first {
            if let Some((path, size)) = &bag {
                let ingest = timed_upload(&server, args.port, path, *size, MCAP, run, "bag")?;
                bag_rates.push(ingest.mb_per_s);
                bag_cpu.push(ingest.cpu_s);
            }
        }
    }
    let ingest_kib = vm_hwm_kib(server.pid())?;
    drop(server);
    println!(
        "ingest: median {:.1} MB/s over {} runs; server peak RSS {:.0} MiB (idle {:.0} MiB)",
        median(rates.clone()),
        args.runs,
        ingest_kib as f64 / 1024.0,
        idle_kib as f64 / 1024.0
    );
    if args.tus {
        let ratios: Vec<f64> = tus_rates.iter().zip(&rates).map(|(t, p)| t / p).collect();
        println!(
            "tus: median {:.1} MB/s; tus / plain POST in the same run: median {:.2} (runs: {})",
            median(tus_rates.clone()),
            median(ratios.clone()),
            ratios
                .iter()
                .map(|r| format!("{r:.2}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    if let Some((path, bag_size)) = &bag {
        // Seconds per drive, not MB/s: the two files differ in size.
        let ratios: Vec<f64> = rates
            .iter()
            .zip(&bag_rates)
            .map(|(bundle_rate, bag_rate)| {
                (bag_rate * 1e6 / *bag_size as f64) / (bundle_rate * 1e6 / size as f64)
            })
            .collect();
        println!(
            "bag: median {:.1} MB/s; drives per second, bag / bundle in the same run: median {:.2} (runs: {})",
            median(bag_rates.clone()),
            median(ratios.clone()),
            ratios.iter().map(|r| format!("{r:.2}")).collect::<Vec<_>>().join(", ")
        );
        // Drives per CPU second: bundle CPU over bag CPU, run by run.
        let cpu_ratios: Vec<f64> = cpu.iter().zip(&bag_cpu).map(|(b, g)| b / g).collect();
        println!(
            "server CPU per drive: bundle median {:.2} s, bag median {:.2} s; bag / bundle in drives per CPU second: median {:.2} (runs: {})",
            median(cpu.clone()),
            median(bag_cpu.clone()),
            median(cpu_ratios.clone()),
            cpu_ratios.iter().map(|r| format!("{r:.2}")).collect::<Vec<_>>().join(", ")
        );
        let server = Server::start(&server_bin, &work.join("data-bag"), args.port)?;
        let idle_kib = vm_hwm_kib(server.pid())?;
        for run in 1..=args.runs {
            timed_upload(&server, args.port, path, *bag_size, MCAP, run, "bag alone")?;
        }
        println!(
            "bag alone: server peak RSS {:.0} MiB (idle {:.0} MiB) after {} ingests",
            vm_hwm_kib(server.pid())? as f64 / 1024.0,
            idle_kib as f64 / 1024.0,
            args.runs
        );
    }

    if args.big_mib > 0 {
        let data = work.join("data-big");
        let server = Server::start(&server_bin, &data, args.port)?;
        let before_kib = vm_hwm_kib(server.pid())?;
        let length = PaddingTar::len(args.big_mib);
        let mut body = PaddingTar::new(args.big_mib);
        let t = Instant::now();
        let (status, response) = http(
            args.port,
            "POST",
            "/v1/recordings",
            Some((&mut body, length)),
        )?;
        let seconds = t.elapsed().as_secs_f64();
        let after_kib = vm_hwm_kib(server.pid())?;
        let kind: serde_json::Value = serde_json::from_str(&response).unwrap_or_default();
        println!(
            "big upload: {:.0} MiB in {seconds:.1} s ({:.0} MB/s), answered {status} {}; server peak RSS {:.0} MiB before, {:.0} MiB after",
            length as f64 / (1u64 << 20) as f64,
            length as f64 / 1e6 / seconds,
            kind["type"],
            before_kib as f64 / 1024.0,
            after_kib as f64 / 1024.0
        );
    }
    Ok(())
}
