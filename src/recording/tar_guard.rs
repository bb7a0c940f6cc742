//! A reader between a tar stream and the `tar` crate that refuses oversized metadata entries.
//!
//! The `tar` crate reads a GNU long name or long link (`././@LongLink`, types `L` and `K`) and
//! a pax extension header (types `x` and `g`) whole into memory before it yields the entry
//! they describe, so none of the unpacker's limits apply to them: a small tar.gz whose long
//! name claims gigabytes of zeros makes the process allocate gigabytes. This reader follows
//! the stream's 512-byte header blocks as the crate reads them, and fails the read as soon as
//! a metadata entry claims more than [`MAX_METADATA_BYTES`], before its data is read. It also
//! caps the whole stream, so the bytes the crate skips or buffers count too.

use std::io::{self, Read};

/// The largest long name, long link or pax header accepted (names are at most 4096 bytes on
/// Linux; pax records of a bundle hold little more).
pub const MAX_METADATA_BYTES: u64 = 64 * 1024;
const BLOCK: u64 = 512;

/// Why the guard stopped the stream; carried inside the `io::Error` the `tar` crate returns.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TarGuardError {
    #[error(
        "a {kind} entry claims {claimed} bytes; long names, long links and pax headers are \
         limited to {max} bytes"
    )]
    MetadataTooLarge {
        kind: &'static str,
        claimed: u64,
        max: u64,
    },
    #[error("the tar stream is longer than {max_bytes} bytes")]
    StreamTooLarge { max_bytes: u64 },
}

impl TarGuardError {
    /// The guard's error if `e` carries one.
    pub fn from_io(e: &io::Error) -> Option<Self> {
        e.get_ref()?.downcast_ref::<Self>().cloned()
    }
}

/// Reads `inner`, checking each tar header block as it passes.
pub struct TarGuard<R> {
    inner: R,
    /// Bytes read so far.
    position: u64,
    /// Where the next header block starts; `None` once the stream can no longer be followed
    /// (a GNU sparse entry, whose extension blocks the crate reads itself: it then rejects
    /// the entry).
    next_header: Option<u64>,
    header: [u8; BLOCK as usize],
    max_stream_bytes: u64,
}

impl<R: Read> TarGuard<R> {
    pub fn new(inner: R, max_stream_bytes: u64) -> Self {
        Self {
            inner,
            position: 0,
            next_header: Some(0),
            header: [0; BLOCK as usize],
            max_stream_bytes,
        }
    }

    /// Follows the bytes `data` (read at `self.position`) through the header blocks.
    fn follow(&mut self, data: &[u8]) -> Result<(), TarGuardError> {
        let start = self.position;
        let end = start + data.len() as u64;
        while let Some(header) = self.next_header {
            if header >= end {
                break;
            }
            // The part of this header block inside `data`.
            let from = header.max(start);
            let to = (header + BLOCK).min(end);
            let block_offset = (from - header) as usize;
            let slice = &data[(from - start) as usize..(to - start) as usize];
            self.header[block_offset..block_offset + slice.len()].copy_from_slice(slice);
            if to < header + BLOCK {
                break;
            }
            self.next_header = self.after_header(header)?;
        }
        Ok(())
    }

    /// The start of the header after the complete header block at `header`.
    fn after_header(&self, header: u64) -> Result<Option<u64>, TarGuardError> {
        let block = &self.header;
        if block.iter().all(|&b| b == 0) {
            // End-of-archive blocks: the crate stops reading after them.
            return Ok(Some(header + BLOCK));
        }
        let size = entry_size(&block[124..136]);
        let kind = match block[156] {
            b'L' => Some("GNU long name"),
            b'K' => Some("GNU long link"),
            b'x' => Some("pax extension"),
            b'g' => Some("pax global"),
            b'S' => return Ok(None),
            _ => None,
        };
        if let Some(kind) = kind {
            if size > MAX_METADATA_BYTES {
                return Err(TarGuardError::MetadataTooLarge {
                    kind,
                    claimed: size,
                    max: MAX_METADATA_BYTES,
                });
            }
        }
        let padded = size.div_ceil(BLOCK).saturating_mul(BLOCK);
        Ok(Some(header.saturating_add(BLOCK).saturating_add(padded)))
    }
}

/// A header's size field: octal ASCII (NUL or space terminated), or GNU base-256 when the
/// first byte's high bit is set. Garbage reads as what its octal digits say; the crate
/// itself rejects such headers.
fn entry_size(field: &[u8]) -> u64 {
    if field[0] & 0x80 != 0 {
        return field[1..]
            .iter()
            .fold(u64::from(field[0] & 0x7f), |acc, &b| {
                acc.saturating_mul(256).saturating_add(u64::from(b))
            });
    }
    field
        .iter()
        .skip_while(|&&b| b == b' ')
        .take_while(|&&b| (b'0'..=b'7').contains(&b))
        .fold(0u64, |acc, &b| {
            acc.saturating_mul(8).saturating_add(u64::from(b - b'0'))
        })
}

impl<R: Read> Read for TarGuard<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        let stop = |e: TarGuardError| io::Error::new(io::ErrorKind::InvalidData, e);
        if self.position + n as u64 > self.max_stream_bytes {
            return Err(stop(TarGuardError::StreamTooLarge {
                max_bytes: self.max_stream_bytes,
            }));
        }
        self.follow(&buf[..n]).map_err(stop)?;
        self.position += n as u64;
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ustar header block of type `kind` claiming `size` bytes.
    fn header(kind: u8, size: u64) -> Vec<u8> {
        let mut h = tar::Header::new_ustar();
        h.set_path("x").unwrap();
        h.set_size(size);
        h.set_entry_type(tar::EntryType::new(kind));
        h.set_cksum();
        h.as_bytes().to_vec()
    }

    /// Reads `stream` through the guard in reads of `chunk` bytes.
    fn read_all(stream: &[u8], chunk: usize, max: u64) -> io::Result<u64> {
        let mut guard = TarGuard::new(stream, max);
        let mut buf = vec![0; chunk];
        let mut total = 0;
        loop {
            match guard.read(&mut buf)? {
                0 => return Ok(total),
                n => total += n as u64,
            }
        }
    }

    #[test]
    fn a_long_name_claiming_gigabytes_is_stopped_at_its_header() {
        let mut stream = header(b'0', 700);
        stream.extend(vec![7u8; 1024]);
        stream.extend(header(b'L', 3 << 30));
        stream.extend(vec![0u8; 4096]);
        for chunk in [1, 100, 512, 4096] {
            let e = read_all(&stream, chunk, u64::MAX).unwrap_err();
            assert_eq!(
                TarGuardError::from_io(&e),
                Some(TarGuardError::MetadataTooLarge {
                    kind: "GNU long name",
                    claimed: 3 << 30,
                    max: MAX_METADATA_BYTES,
                }),
                "chunk {chunk}"
            );
        }
    }

    #[test]
    fn ordinary_entries_and_small_long_names_pass() {
        let mut stream = header(b'L', 300);
        stream.extend(vec![b'a'; 512]);
        // A regular file far larger than the metadata cap: its data is not metadata.
        stream.extend(header(b'0', 200_000));
        stream.extend(vec![1u8; 200_192]);
        stream.extend(vec![0u8; 1024]);
        let len = stream.len() as u64;
        assert_eq!(read_all(&stream, 333, u64::MAX).unwrap(), len);
        // The whole stream is capped too.
        let e = read_all(&stream, 333, len - 1).unwrap_err();
        assert_eq!(
            TarGuardError::from_io(&e),
            Some(TarGuardError::StreamTooLarge { max_bytes: len - 1 })
        );
    }

    #[test]
    fn sizes_parse_in_octal_and_base_256() {
        assert_eq!(entry_size(b"00000001750\0"), 1000);
        assert_eq!(entry_size(b"     1750 \0\0"), 1000);
        let mut b = [0u8; 12];
        b[0] = 0x80;
        b[4..].copy_from_slice(&(5u64 << 30).to_be_bytes());
        assert_eq!(entry_size(&b), 5 << 30);
    }
}
