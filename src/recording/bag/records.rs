//! Every message of a memory-mapped MCAP file, read in place: records are parsed straight
//! from the map, each chunk is decompressed once into a buffer reused for the next, and a
//! message's bytes are borrowed from the map or that buffer, never copied.
//!
//! Why not `mcap::MessageStream`: its sans-io reader copies the file into a zeroed buffer
//! and each message out again, about 0.09 s of CPU for a 10-minute drive, which kept a bag's
//! ingest below a bundle's (docs/benchmarks.md). Record parsing, schema and channel linking
//! stay the crate's (`mcap::read::parse_record`, `ChannelAccumulator`).

use std::io::Read;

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

/// The decompressed records of chunks, one buffer kept for the whole file.
#[derive(Default)]
struct ChunkBuffer {
    data: Vec<u8>,
    zstd: Option<zstd::bulk::Decompressor<'static>>,
}

impl ChunkBuffer {
    /// The chunk's records: borrowed from the file when uncompressed, else decompressed into
    /// the buffer; sizes and (when written) the CRC checked.
    fn records<'s, 'f: 's>(
        &'s mut self,
        header: &ChunkHeader,
        compressed: &'f [u8],
        at: usize,
    ) -> Result<&'s [u8], RecordError> {
        let size = usize::try_from(header.uncompressed_size)
            .map_err(|_| corrupt(format!("the chunk at byte {at} is too large")))?;
        let data: &[u8] = match header.compression.as_str() {
            "" => compressed,
            "zstd" => {
                self.data.clear();
                self.data.reserve(size);
                let decompressor = match &mut self.zstd {
                    Some(d) => d,
                    None => self.zstd.insert(
                        zstd::bulk::Decompressor::new()
                            .map_err(|e| corrupt(format!("zstd: {e}")))?,
                    ),
                };
                decompressor
                    .decompress_to_buffer(compressed, &mut self.data)
                    .map_err(|e| corrupt(format!("the zstd chunk at byte {at}: {e}")))?;
                &self.data
            }
            "lz4" => {
                self.data.clear();
                self.data.reserve(size);
                lz4::Decoder::new(compressed)
                    .and_then(|d| d.take(size as u64 + 1).read_to_end(&mut self.data))
                    .map_err(|e| corrupt(format!("the lz4 chunk at byte {at}: {e}")))?;
                &self.data
            }
            other => {
                return Err(corrupt(format!(
                    "the chunk at byte {at} is compressed with {other:?}, not zstd or lz4"
                )))
            }
        };
        if data.len() != size {
            return Err(corrupt(format!(
                "the chunk at byte {at} holds {} bytes, its header says {size}",
                data.len()
            )));
        }
        // A CRC of 0 means none was written.
        if header.uncompressed_crc != 0 && crc32fast::hash(data) != header.uncompressed_crc {
            return Err(corrupt(format!(
                "the chunk at byte {at} fails its CRC check"
            )));
        }
        Ok(data)
    }
}

/// Calls `visit` with every message of the MCAP file `file` in file order, linked to its
/// channel; stops at the first error, `visit`'s included (`E` carries both).
pub fn for_each_message<E: From<RecordError>>(
    file: &[u8],
    mut visit: impl FnMut(mcap::Message<'_>) -> Result<(), E>,
) -> Result<(), E> {
    let body = file
        .strip_prefix(mcap::MAGIC)
        .ok_or_else(|| corrupt("no MCAP magic at the start"))?;
    let mut channels = ChannelAccumulator::default();
    let mut chunk = ChunkBuffer::default();
    let top = Records {
        buf: body,
        offset: 0,
        base: mcap::MAGIC.len(),
        what: "the file",
    };
    for record in top {
        let (opcode, body, at) = record?;
        match opcode {
            op::CHUNK => {
                if let Record::Chunk { header, data } = parse(opcode, body, at)? {
                    let records = Records {
                        buf: chunk.records(&header, &data, at)?,
                        offset: 0,
                        base: 0,
                        what: "a chunk",
                    };
                    for record in records {
                        let (opcode, body, inner_at) = record
                            .map_err(|e| corrupt(format!("in the chunk at byte {at}: {e}")))?;
                        visit_record(&mut channels, opcode, body, inner_at, &mut visit)?;
                    }
                }
            }
            op::DATA_END | op::FOOTER => return Ok(()),
            _ => visit_record(&mut channels, opcode, body, at, &mut visit)?,
        }
    }
    Err(corrupt("the file ends before its data section does (cut short?)").into())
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
