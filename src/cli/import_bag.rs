//! `terrasense import-bag`: a ROS 2 bag converted offline into a recording bundle tar, the
//! same conversion `POST /v1/recordings` does for an uploaded bag.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use terrasense::recording::bag::{self, BagOptions};
use terrasense::recording::bundle::{validate_bundle, ValidateOptions};
use terrasense::service::IngestLimits;

#[derive(Debug, clap::Args)]
pub struct ImportBagArgs {
    /// A `.mcap` file, or a rosbag2 folder (`metadata.yaml` and its `.mcap` files).
    pub bag: PathBuf,
    /// The bundle tar to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Image topic (default: the bag's only CompressedImage or Image topic).
    #[arg(long)]
    pub image_topic: Option<String>,
    /// CameraInfo topic (default: the only one).
    #[arg(long)]
    pub camera_info_topic: Option<String>,
    /// AudioDataStamped or AudioData topic (default: the only one).
    #[arg(long)]
    pub audio_topic: Option<String>,
    /// AudioInfo topic (default: the only one).
    #[arg(long)]
    pub audio_info_topic: Option<String>,
    /// World frame of the poses (default `map`, else `odom` when the bag has no `map`).
    #[arg(long)]
    pub world_frame: Option<String>,
    /// Robot body frame (default `base_link`).
    #[arg(long)]
    pub base_frame: Option<String>,
    /// Robot id of the bundle (default: the bag's file name).
    #[arg(long)]
    pub robot_id: Option<String>,
    /// Ground within this distance of the path counts as traversed, metres (default 0.4).
    #[arg(long)]
    pub footprint_radius_m: Option<f64>,
    /// The ground point the microphone hears, `x,y` in base_link (default `0,0`).
    #[arg(long)]
    pub audio_contact_point: Option<String>,
}

/// The bag's `.mcap` files and its name.
fn bag_files(bag: &Path) -> anyhow::Result<(Vec<PathBuf>, String)> {
    let file_name = bag
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    if bag.is_file() {
        return Ok((vec![bag.to_path_buf()], bag::bag_name_of(&file_name)));
    }
    if !bag.is_dir() {
        bail!("{}: no such file or folder", bag.display());
    }
    let mut names = Vec::new();
    for entry in std::fs::read_dir(bag).with_context(|| format!("reading {}", bag.display()))? {
        names.push(entry?.file_name().to_string_lossy().into_owned());
    }
    names.sort();
    let files = bag::mcap_files_in(bag, &names)?;
    Ok((files, bag::bag_name_of(&file_name)))
}

pub fn run(args: ImportBagArgs) -> anyhow::Result<()> {
    let options = BagOptions {
        image_topic: args.image_topic,
        camera_info_topic: args.camera_info_topic,
        audio_topic: args.audio_topic,
        audio_info_topic: args.audio_info_topic,
        world_frame: args.world_frame,
        base_frame: args.base_frame,
        robot_id: args.robot_id,
        footprint_radius_m: args.footprint_radius_m,
        audio_contact_point: args.audio_contact_point,
        max_frames: None,
    };
    let (files, name) = bag_files(&args.bag)?;
    let started = std::time::Instant::now();
    let work = tempfile::tempdir().context("creating a work folder")?;
    let bundle_dir = work.path().join(&name);
    std::fs::create_dir(&bundle_dir)?;
    let report = bag::convert(&files, &name, &options, &bundle_dir)
        .with_context(|| format!("reading {}", args.bag.display()))?;
    // The offline tool rejects what the service would.
    let validated = validate_bundle(
        &bundle_dir,
        report.files.clone(),
        ValidateOptions {
            max_image_side: IngestLimits::default().max_image_side,
        },
    )
    .with_context(|| format!("the bundle read from {}", args.bag.display()))?;
    let out = std::fs::File::create(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut tar = tar::Builder::new(std::io::BufWriter::new(out));
    tar.append_dir_all(&name, &bundle_dir)
        .and_then(|()| tar.into_inner().map(drop))
        .with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!(
        "{}: {} frames on {}, {:.1} s of audio on {}, {} poses of {} in {}; {} clips kept, in {:.1} s",
        args.bag.display(),
        report.frames,
        report.image_topic,
        validated.audio.duration_s,
        report.audio_topic,
        report.poses,
        report.base_frame,
        report.world_frame,
        validated.clips_kept,
        started.elapsed().as_secs_f64()
    );
    println!("{}", args.out.display());
    Ok(())
}
