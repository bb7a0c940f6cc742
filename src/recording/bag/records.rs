//! Every message of a memory-mapped MCAP file, read in place: records are parsed straight
//! from the map, each chunk is decompressed once into a buffer reused for the next, and a
//! message's bytes are borrowed from the map or that buffer, never copied.
//!
//! Why not `mcap::MessageStream`: its sans-io reader copies the file into a zeroed buffer
//! and each message out again, about 0.09 s of CPU for a 10-minute drive, which kept a bag's
//! ingest below a bundle's (docs/benchmarks.md). Record parsing, schema and channel linking
//! stay the crate's (`mcap::read::parse_record`, `ChannelAccumulator`).

use std::io::Read;
use std::sync::mpsc::{channel, sync_channel, Receiver, SyncSender};

use mcap::read::{parse_record, ChannelAccumulator};
use mcap::records::{op, ChunkHeader, Record};

/// What went wrong reading a file's records, to be named with the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{0}")]
    Corrupt(String),
}

fn corrupt(detail: impl Into<String>) -> RecordError {
    RecordError::Corrupt(detail.into())
}

/// Opcode (1 byte) and body length (8 bytes, little-endian) before every record's body.
const RECORD_HEADER_BYTES: usize = 9;

/// Splits `buf` into `(opcode, body, offset of the record)` records, failing on one that
/// runs past the end. `base` is `buf`'s offset in the file, for errors.
struct Records<'a> {
    buf: &'a [u8],
    offset: usize,
    base: usize,
    what: &'static str,
}

impl<'a> Iterator for Records<'a> {
    type Item = Result<(u8, &'a [u8], usize), RecordError>;

    fn next(&mut self) -> Option<Self::Item> {
        let rest = &self.buf[self.offset..];
        if rest.is_empty() {
            return None;
        }
        let at = self.base + self.offset;
        let Some(header) = rest.get(..RECORD_HEADER_BYTES) else {
            self.offset = self.buf.len();
            return Some(Err(corrupt(format!(
                "{} ends inside a record header at byte {at}",
                self.what
            ))));
        };
        let length = u64::from_le_bytes(header[1..].try_into().expect("8 bytes"));
        let body = usize::try_from(length)
            .ok()
            .and_then(|len| rest.get(RECORD_HEADER_BYTES..RECORD_HEADER_BYTES.checked_add(len)?));
        let Some(body) = body else {
            self.offset = self.buf.len();
            return Some(Err(corrupt(format!(
                "the record at byte {at} ({length} bytes) runs past the end of {}",
                self.what
            ))));
        };
        self.offset += RECORD_HEADER_BYTES + body.len();
        Some(Ok((header[0], body, at)))
    }
}

/// A chunk's records: borrowed from the file when uncompressed, else decompressed.
enum ChunkData<'f> {
    Borrowed(&'f [u8]),
    Owned(Vec<u8>),
}

impl ChunkData<'_> {
    fn bytes(&self) -> &[u8] {
        match self {
            ChunkData::Borrowed(bytes) => bytes,
            ChunkData::Owned(bytes) => bytes,
        }
    }
}

/// What the reading thread hands on, in file order.
enum Item<'f> {
    /// A record outside chunks (schemas and channels may stand there).
    Record {
        opcode: u8,
        body: &'f [u8],
        at: usize,
    },
    Chunk {
        data: ChunkData<'f>,
        at: usize,
    },
    /// The data section's end.
    End,
}

/// Decompresses chunks; `spare` is a buffer handed back by the consumer, reused.
#[derive(Default)]
struct Decompression {
    zstd: Option<zstd::bulk::Decompressor<'static>>,
}

impl Decompression {
    /// The chunk's records, decompressed into `buffer` when compressed; sizes and (when
    /// written) the CRC checked.
    fn chunk<'f>(
        &mut self,
        header: &ChunkHeader,
        compressed: &'f [u8],
        at: usize,
        mut buffer: Vec<u8>,
    ) -> Result<ChunkData<'f>, RecordError> {
        let size = usize::try_from(header.uncompressed_size)
            .map_err(|_| corrupt(format!("the chunk at byte {at} is too large")))?;
        buffer.clear();
        let data = match header.compression.as_str() {
            "" => ChunkData::Borrowed(compressed),
            "zstd" => {
                buffer.reserve(size);
                let decompressor = match &mut self.zstd {
                    Some(d) => d,
                    None => self.zstd.insert(
                        zstd::bulk::Decompressor::new()
                            .map_err(|e| corrupt(format!("zstd: {e}")))?,
                    ),
                };
                decompressor
                    .decompress_to_buffer(compressed, &mut buffer)
                    .map_err(|e| corrupt(format!("the zstd chunk at byte {at}: {e}")))?;
                ChunkData::Owned(buffer)
            }
            "lz4" => {
                buffer.reserve(size);
                lz4::Decoder::new(compressed)
                    .and_then(|d| d.take(size as u64 + 1).read_to_end(&mut buffer))
                    .map_err(|e| corrupt(format!("the lz4 chunk at byte {at}: {e}")))?;
                ChunkData::Owned(buffer)
            }
            other => {
                return Err(corrupt(format!(
                    "the chunk at byte {at} is compressed with {other:?}, not zstd or lz4"
                )))
            }
        };
        let bytes = data.bytes();
        if bytes.len() != size {
            return Err(corrupt(format!(
                "the chunk at byte {at} holds {} bytes, its header says {size}",
                bytes.len()
            )));
        }
        // A CRC of 0 means none was written.
        if header.uncompressed_crc != 0 && crc32fast::hash(bytes) != header.uncompressed_crc {
            return Err(corrupt(format!(
                "the chunk at byte {at} fails its CRC check"
            )));
        }
        Ok(data)
    }
}

/// Chunks read ahead: at most this many wait decompressed for the consumer.
const CHUNKS_AHEAD: usize = 2;

/// The reading thread: walks the file's top-level records, decompresses and checks chunks
/// and sends them on, until the data section ends, an error (sent too) or the consumer hangs
/// up.
fn read_ahead<'f>(
    body: &'f [u8],
    items: SyncSender<Result<Item<'f>, RecordError>>,
    spare: Receiver<Vec<u8>>,
) {
    let mut decompression = Decompression::default();
    let top = Records {
        buf: body,
        offset: 0,
        base: mcap::MAGIC.len(),
        what: "the file",
    };
    let mut next = |record: Result<(u8, &'f [u8], usize), RecordError>| -> Result<
        Option<Item<'f>>,
        RecordError,
    > {
        let (opcode, body, at) = record?;
        Ok(match opcode {
            op::CHUNK => match parse(opcode, body, at)? {
                Record::Chunk { header, data } => {
                    // The records are a chunk's last field: the same bytes, borrowed from
                    // the file for as long as the file lives, whatever `parse` gave back.
                    let data = &body[body.len() - data.len()..];
                    let buffer = spare.try_recv().unwrap_or_default();
                    Some(Item::Chunk {
                        data: decompression.chunk(&header, data, at, buffer)?,
                        at,
                    })
                }
                _ => None,
            },
            op::DATA_END | op::FOOTER => Some(Item::End),
            op::SCHEMA | op::CHANNEL | op::MESSAGE => Some(Item::Record { opcode, body, at }),
            // Indexes, attachments, metadata: not read.
            _ => None,
        })
    };
    for record in top {
        match next(record) {
            Ok(None) => continue,
            Ok(Some(item)) => {
                let end = matches!(item, Item::End);
                if items.send(Ok(item)).is_err() || end {
                    return;
                }
            }
            Err(e) => {
                let _ = items.send(Err(e));
                return;
            }
        }
    }
    let _ = items.send(Err(corrupt(
        "the file ends before its data section does (cut short?)",
    )));
}

/// Calls `visit` with every message of the MCAP file `file` in file order, linked to its
/// channel; stops at the first error, `visit`'s included (`E` carries both).
///
/// A second thread reads ahead: it decompresses and checks the next chunks while `visit`
/// handles this one's messages, so a compressed bag costs the ingest little more wall time
/// than an uncompressed one (docs/benchmarks.md).
pub fn for_each_message<E: From<RecordError>>(
    file: &[u8],
    mut visit: impl FnMut(mcap::Message<'_>) -> Result<(), E>,
) -> Result<(), E> {
    let body = file
        .strip_prefix(mcap::MAGIC)
        .ok_or_else(|| corrupt("no MCAP magic at the start"))?;
    std::thread::scope(|scope| {
        let (item_tx, items) = sync_channel(CHUNKS_AHEAD);
        let (spare, spare_rx) = channel();
        scope.spawn(move || read_ahead(body, item_tx, spare_rx));
        let mut channels = ChannelAccumulator::default();
        // Returning drops `items`, which stops the reading thread before the scope joins it.
        for item in items {
            match item? {
                Item::Record { opcode, body, at } => {
                    visit_record(&mut channels, opcode, body, at, &mut visit)?
                }
                Item::Chunk { data, at } => {
                    let records = Records {
                        buf: data.bytes(),
                        offset: 0,
                        base: 0,
                        what: "a chunk",
                    };
                    for record in records {
                        let (opcode, body, inner_at) = record
                            .map_err(|e| corrupt(format!("in the chunk at byte {at}: {e}")))?;
                        visit_record(&mut channels, opcode, body, inner_at, &mut visit)?;
                    }
                    if let ChunkData::Owned(buffer) = data {
                        let _ = spare.send(buffer);
                    }
                }
                Item::End => return Ok(()),
            }
        }
        // The reading thread always sends the end or an error first, unless it panicked (which
        // the scope then raises).
        Err(corrupt("the reading thread stopped early").into())
    })
}

/// Links schemas and channels, and hands each message to `visit`; other records (indexes,
/// attachments, metadata) are skipped unparsed.
fn visit_record<E: From<RecordError>>(
    channels: &mut ChannelAccumulator<'static>,
    opcode: u8,
    body: &[u8],
    at: usize,
    visit: &mut impl FnMut(mcap::Message<'_>) -> Result<(), E>,
) -> Result<(), E> {
    if !matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
        return Ok(());
    }
    let linked = |e: mcap::McapError| corrupt(format!("the record at byte {at}: {e}"));
    match parse(opcode, body, at)? {
        Record::Schema { header, data } => {
            channels
                .add_schema_from_slice(header, &data)
                .map_err(linked)?;
        }
        Record::Channel(channel) => channels.add_channel(channel).map_err(linked)?,
        Record::Message { header, data } => {
            let channel = channels.get(header.channel_id).ok_or_else(|| {
                corrupt(format!(
                    "the message at byte {at} names channel {}, which no record defines",
                    header.channel_id
                ))
            })?;
            visit(mcap::Message {
                channel,
                sequence: header.sequence,
                log_time: header.log_time,
                publish_time: header.publish_time,
                data,
            })?;
        }
        _ => {}
    }
    Ok(())
}

fn parse(opcode: u8, body: &[u8], at: usize) -> Result<Record<'_>, RecordError> {
    parse_record(opcode, body).map_err(|e| corrupt(format!("the record at byte {at}: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use std::io::Cursor;

    /// An MCAP of `n` messages on one channel, message k holding `k` repeated k + 1 times,
    /// small chunks so that there are several.
    fn mcap_file(n: u8, compression: Option<mcap::Compression>) -> Vec<u8> {
        let mut writer = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(64))
            .create(Cursor::new(Vec::new()))
            .unwrap();
        let schema = writer
            .add_schema("test/msg/Bytes", "ros2msg", b"uint8[] data")
            .unwrap();
        let channel = writer
            .add_channel(schema, "/bytes", "cdr", &BTreeMap::new())
            .unwrap();
        for k in 0..n {
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: u32::from(k),
                log_time: u64::from(k) * 1000,
                publish_time: u64::from(k) * 1000,
            };
            writer
                .write_to_known_channel(&header, &vec![k; usize::from(k) + 1])
                .unwrap();
        }
        writer.finish().unwrap();
        writer.into_inner().into_inner()
    }

    fn read_all(file: &[u8]) -> Result<Vec<(String, u32, Vec<u8>)>, RecordError> {
        let mut seen = Vec::new();
        for_each_message(file, |m: mcap::Message<'_>| {
            seen.push((m.channel.topic.clone(), m.sequence, m.data.to_vec()));
            Ok::<_, RecordError>(())
        })?;
        Ok(seen)
    }

    #[test]
    fn every_message_is_read_in_order_whatever_the_compression() {
        for compression in [
            None,
            Some(mcap::Compression::Zstd),
            Some(mcap::Compression::Lz4),
        ] {
            let seen = read_all(&mcap_file(40, compression)).unwrap();
            assert_eq!(seen.len(), 40, "{compression:?}");
            for (k, (topic, sequence, data)) in seen.into_iter().enumerate() {
                assert_eq!((topic.as_str(), sequence), ("/bytes", k as u32));
                assert_eq!(data, vec![k as u8; k + 1], "{compression:?}");
            }
        }
    }

    #[test]
    fn a_file_cut_anywhere_before_its_data_end_is_an_error_never_a_panic() {
        let file = mcap_file(20, Some(mcap::Compression::Zstd));
        let whole = read_all(&file).unwrap().len();
        for cut in (0..file.len()).step_by(7) {
            // A cut past the data section's end loses only the summary, which is not read.
            if let Ok(seen) = read_all(&file[..cut]) {
                assert_eq!(seen.len(), whole, "cut at {cut} of {}", file.len());
            }
        }
        assert!(read_all(&file[..file.len() / 2]).is_err());
        assert!(read_all(b"not an mcap file").is_err());
    }

    #[derive(Debug, PartialEq)]
    enum Stop {
        At(u32),
        Record(String),
    }

    impl From<RecordError> for Stop {
        fn from(e: RecordError) -> Self {
            Stop::Record(e.to_string())
        }
    }

    #[test]
    fn an_error_of_the_visitor_stops_the_reading_thread_and_is_returned() {
        // Many small zstd chunks, so the reading thread is still ahead when the visitor stops.
        let file = mcap_file(200, Some(mcap::Compression::Zstd));
        let mut seen = 0;
        let result = for_each_message(&file, |m: mcap::Message<'_>| {
            seen += 1;
            match m.sequence {
                3 => Err(Stop::At(3)),
                _ => Ok(()),
            }
        });
        assert_eq!(result, Err(Stop::At(3)));
        assert_eq!(seen, 4);
    }

    #[test]
    fn a_damaged_chunk_fails_its_crc() {
        let mut file = mcap_file(20, None);
        // Message 19's bytes (twenty 19s) lie in the last chunk; flip one.
        let at = file.windows(20).rposition(|w| w == [19u8; 20]).unwrap();
        file[at] ^= 0xff;
        let err = read_all(&file).unwrap_err();
        assert!(err.to_string().contains("CRC"), "{err}");
    }
}
