//! Reading every message of an MCAP bag: the service's in-place reader
//! (`recording::bag::records::for_each_message`) against `mcap::MessageStream` (which copies
//! the file through its sans-io buffer and each message out of it), on the same bytes in
//! memory, alternated; the median of `--runs` passes each.
//!
//!     target/release/terrasense bench-ingest --minutes 10 --runs 1 --big-mib 0 --bag \
//!         --bag-compression zstd --work-dir target/ingest-zstd
//!     cargo bench --bench bag_read -- --bag target/ingest-zstd/bundle.mcap --runs 9

use std::path::PathBuf;
use std::time::Instant;

use terrasense::recording::bag::records::{for_each_message, RecordError};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let mut bag: Option<PathBuf> = None;
    let mut runs = 9usize;
    let mut args = std::env::args().skip(1);
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--bag" => bag = args.next().map(PathBuf::from),
            "--runs" => runs = args.next().unwrap_or_default().parse()?,
            _ => {} // cargo bench passes --bench
        }
    }
    let bag = bag.ok_or_else(|| anyhow::anyhow!("--bag PATH is required"))?;
    let file = std::fs::read(&bag)?;
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    let (mut ours_bytes, mut theirs_bytes) = (0usize, 0usize);
    for _ in 0..runs {
        let t = Instant::now();
        ours_bytes = 0;
        for_each_message(&file, |m: mcap::Message<'_>| {
            ours_bytes += m.data.len();
            Ok::<_, RecordError>(())
        })?;
        ours.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        theirs_bytes = 0;
        let options = mcap::read::Options::ValidateChunkCrcs.into();
        for message in mcap::MessageStream::new_with_options(&file, options)? {
            theirs_bytes += message?.data.len();
        }
        theirs.push(t.elapsed().as_secs_f64());
    }
    anyhow::ensure!(
        ours_bytes == theirs_bytes,
        "the readers read different bytes"
    );
    let (ours, theirs) = (median(ours), median(theirs));
    println!(
        "{}: {:.1} MB, {:.1} MB of messages; in-place reader {:.1} ms, mcap::MessageStream {:.1} ms (median of {runs}); ratio {:.2}",
        bag.display(),
        file.len() as f64 / 1e6,
        ours_bytes as f64 / 1e6,
        ours * 1e3,
        theirs * 1e3,
        theirs / ours
    );
    Ok(())
}
