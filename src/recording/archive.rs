//! Unpacking an uploaded bundle archive (tar, tar.gz or zip) safely into a folder.
//!
//! Uploads come from the field and are untrusted: absolute paths, `..` components, links
//! (symbolic and hard) and special files are rejected, not sanitised; the number of entries
//! and the bytes written (decompressed, counted while copying, so a gzip or zip bomb stops at
//! the cap) are bounded, and so are a tar's metadata entries and its whole stream
//! ([`super::tar_guard`]); files are created with `create_new`, so nothing existing is
//! overwritten.

use std::fs::{File, OpenOptions};
use std::io::{BufReader, Read, Seek, Write};
use std::path::{Component, Path, PathBuf};

use super::tar_guard::{TarGuard, TarGuardError, MAX_METADATA_BYTES};

/// The archive formats the service accepts, by media type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArchiveFormat {
    /// `application/x-tar`.
    Tar,
    /// `application/gzip`: a gzip-compressed tar.
    TarGz,
    /// `application/zip`.
    Zip,
}

impl ArchiveFormat {
    /// The format a `Content-Type` names (parameters such as `; charset=` are ignored).
    pub fn from_media_type(content_type: &str) -> Option<Self> {
        let essence = content_type
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase();
        match essence.as_str() {
            "application/x-tar" | "application/tar" => Some(Self::Tar),
            "application/gzip" | "application/x-gzip" | "application/x-gtar" => Some(Self::TarGz),
            "application/zip" | "application/x-zip-compressed" => Some(Self::Zip),
            _ => None,
        }
    }

    /// The format the first bytes show: gzip's `1f 8b`, zip's `PK\x03\x04` (or the empty
    /// archive's `PK\x05\x06`), tar's `ustar` magic at offset 257.
    pub fn sniff(head: &[u8]) -> Option<Self> {
        if head.starts_with(&[0x1f, 0x8b]) {
            Some(Self::TarGz)
        } else if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
            Some(Self::Zip)
        } else if head.len() >= 262 && &head[257..262] == b"ustar" {
            Some(Self::Tar)
        } else {
            None
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Tar => "tar",
            Self::TarGz => "tar.gz",
            Self::Zip => "zip",
        }
    }

    pub fn media_type(self) -> &'static str {
        match self {
            Self::Tar => "application/x-tar",
            Self::TarGz => "application/gzip",
            Self::Zip => "application/zip",
        }
    }
}

/// Caps against archive bombs.
#[derive(Debug, Clone, Copy)]
pub struct ExtractLimits {
    pub max_entries: usize,
    pub max_unpacked_bytes: u64,
}

/// Why an archive was not unpacked. `path` is the entry's name as written in the archive.
#[derive(Debug, thiserror::Error)]
pub enum ArchiveError {
    #[error("the {format} archive is truncated or corrupt: {detail}")]
    Unreadable {
        format: &'static str,
        detail: String,
    },
    #[error("entry {path:?} is unsafe: {reason}")]
    UnsafePath { path: String, reason: &'static str },
    #[error("entry {path:?} is a {kind}; bundles hold only regular files and folders")]
    NotARegularFile { path: String, kind: &'static str },
    #[error("entry {path:?} appears twice, or a file and a folder share its name")]
    Duplicate { path: String },
    #[error("the archive has more than {max} entries")]
    TooManyEntries { max: usize },
    #[error("the archive unpacks to more than {max_bytes} bytes (stopped at entry {path:?})")]
    TooLarge { max_bytes: u64, path: String },
    /// A tar metadata entry or the whole tar stream over its cap (`tar_guard`).
    #[error(transparent)]
    TarGuard(#[from] TarGuardError),
    #[error("I/O error writing {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// One unpacked regular file; `path` is relative with `/` separators.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExtractedFile {
    pub path: String,
    pub size: u64,
}

/// Checks an entry name and returns its normalised relative form (`./a//b` → `a/b`).
/// Used for archive entries and for paths that bundle files name (frames.csv rows).
pub fn safe_relative_path(name: &str) -> Result<String, &'static str> {
    if name.contains('\\') {
        return Err("backslashes are not allowed in paths");
    }
    if name.contains('\0') {
        return Err("NUL bytes are not allowed in paths");
    }
    let mut parts = Vec::new();
    for component in Path::new(name).components() {
        match component {
            Component::Normal(part) => match part.to_str() {
                Some(part) => parts.push(part),
                None => return Err("the path is not UTF-8"),
            },
            Component::CurDir => {}
            Component::ParentDir => return Err("`..` components are not allowed"),
            Component::RootDir | Component::Prefix(_) => {
                return Err("absolute paths are not allowed")
            }
        }
    }
    if parts.is_empty() {
        return Err("the path is empty");
    }
    Ok(parts.join("/"))
}

/// Counts entries and bytes against the limits while unpacking.
struct Unpacker<'a> {
    dest: &'a Path,
    limits: ExtractLimits,
    format: &'static str,
    entries: usize,
    bytes: u64,
    files: Vec<ExtractedFile>,
}

impl<'a> Unpacker<'a> {
    fn count_entry(&mut self) -> Result<(), ArchiveError> {
        self.entries += 1;
        if self.entries > self.limits.max_entries {
            return Err(ArchiveError::TooManyEntries {
                max: self.limits.max_entries,
            });
        }
        Ok(())
    }

    fn target(&self, name: &str) -> Result<(String, PathBuf), ArchiveError> {
        let relative = safe_relative_path(name).map_err(|reason| ArchiveError::UnsafePath {
            path: name.to_string(),
            reason,
        })?;
        let target = self.dest.join(&relative);
        Ok((relative, target))
    }

    fn make_dir(&mut self, name: &str) -> Result<(), ArchiveError> {
        let (_, target) = self.target(name)?;
        if target.is_file() {
            return Err(ArchiveError::Duplicate {
                path: name.to_string(),
            });
        }
        std::fs::create_dir_all(&target).map_err(|source| ArchiveError::Io {
            path: name.to_string(),
            source,
        })
    }

    /// Copies one file's content, counting decompressed bytes against the cap.
    fn write_file(&mut self, name: &str, content: &mut dyn Read) -> Result<(), ArchiveError> {
        let (relative, target) = self.target(name)?;
        let io = |source| ArchiveError::Io {
            path: name.to_string(),
            source,
        };
        if let Some(parent) = target.parent() {
            if parent.is_file() {
                return Err(ArchiveError::Duplicate {
                    path: name.to_string(),
                });
            }
            std::fs::create_dir_all(parent).map_err(io)?;
        }
        let mut file = match OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&target)
        {
            Ok(file) => file,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                return Err(ArchiveError::Duplicate {
                    path: name.to_string(),
                })
            }
            Err(e) => return Err(io(e)),
        };
        let remaining = self.limits.max_unpacked_bytes.saturating_sub(self.bytes);
        let mut limited = content.take(remaining.saturating_add(1));
        let copied = copy_counting(&mut limited, &mut file).map_err(|e| match e {
            CopyError::Read(e) => match TarGuardError::from_io(&e) {
                Some(guard) => ArchiveError::TarGuard(guard),
                None => ArchiveError::Unreadable {
                    format: self.format,
                    detail: format!("entry {name:?}: {e}"),
                },
            },
            CopyError::Write(e) => io(e),
        })?;
        if copied > remaining {
            return Err(ArchiveError::TooLarge {
                max_bytes: self.limits.max_unpacked_bytes,
                path: name.to_string(),
            });
        }
        self.bytes += copied;
        self.files.push(ExtractedFile {
            path: relative,
            size: copied,
        });
        Ok(())
    }
}

enum CopyError {
    Read(std::io::Error),
    Write(std::io::Error),
}

/// `io::copy`, but telling read errors (a corrupt archive) from write errors (our disk).
fn copy_counting(reader: &mut dyn Read, writer: &mut File) -> Result<u64, CopyError> {
    let mut buffer = vec![0u8; 64 * 1024];
    let mut total = 0u64;
    loop {
        let n = match reader.read(&mut buffer) {
            Ok(0) => return Ok(total),
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(CopyError::Read(e)),
        };
        writer.write_all(&buffer[..n]).map_err(CopyError::Write)?;
        total += n as u64;
    }
}

/// Unpacks `archive` into the empty folder `dest`; returns the regular files written.
pub fn extract(
    archive: &Path,
    format: ArchiveFormat,
    dest: &Path,
    limits: ExtractLimits,
) -> Result<Vec<ExtractedFile>, ArchiveError> {
    let file = File::open(archive).map_err(|source| ArchiveError::Io {
        path: archive.display().to_string(),
        source,
    })?;
    let mut unpacker = Unpacker {
        dest,
        limits,
        format: format.as_str(),
        entries: 0,
        bytes: 0,
        files: Vec::new(),
    };
    let reader = BufReader::with_capacity(256 * 1024, file);
    // Headers, padding and metadata on top of the file data the limits allow.
    let max_stream = limits
        .max_unpacked_bytes
        .saturating_add((limits.max_entries as u64).saturating_mul(2048))
        .saturating_add(2 * MAX_METADATA_BYTES);
    match format {
        ArchiveFormat::Tar => extract_tar(TarGuard::new(reader, max_stream), &mut unpacker)?,
        ArchiveFormat::TarGz => extract_tar(
            TarGuard::new(flate2::read::MultiGzDecoder::new(reader), max_stream),
            &mut unpacker,
        )?,
        ArchiveFormat::Zip => extract_zip(reader, &mut unpacker)?,
    }
    Ok(unpacker.files)
}

fn extract_tar(reader: impl Read, unpacker: &mut Unpacker<'_>) -> Result<(), ArchiveError> {
    use tar::EntryType;
    let format = unpacker.format;
    let unreadable = |e: std::io::Error| match TarGuardError::from_io(&e) {
        Some(guard) => ArchiveError::TarGuard(guard),
        None => ArchiveError::Unreadable {
            format,
            detail: e.to_string(),
        },
    };
    let mut archive = tar::Archive::new(reader);
    let entries = archive.entries().map_err(unreadable)?;
    for entry in entries {
        let mut entry = entry.map_err(unreadable)?;
        unpacker.count_entry()?;
        let name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
        let kind = match entry.header().entry_type() {
            EntryType::Regular | EntryType::Continuous => {
                unpacker.write_file(&name, &mut entry)?;
                continue;
            }
            EntryType::Directory => {
                unpacker.make_dir(&name)?;
                continue;
            }
            // pax global headers carry metadata only.
            EntryType::XGlobalHeader => continue,
            EntryType::Symlink => "symbolic link",
            EntryType::Link => "hard link",
            EntryType::Char => "character device",
            EntryType::Block => "block device",
            EntryType::Fifo => "FIFO",
            EntryType::GNUSparse => "sparse file",
            _ => "special entry",
        };
        return Err(ArchiveError::NotARegularFile { path: name, kind });
    }
    Ok(())
}

/// The file type bits of a Unix mode, as zip stores them in the external attributes.
const S_IFMT: u32 = 0o170000;
const S_IFREG: u32 = 0o100000;
const S_IFDIR: u32 = 0o040000;
const S_IFLNK: u32 = 0o120000;

fn extract_zip(reader: impl Read + Seek, unpacker: &mut Unpacker<'_>) -> Result<(), ArchiveError> {
    let unreadable = |e: zip::result::ZipError| ArchiveError::Unreadable {
        format: "zip",
        detail: e.to_string(),
    };
    let mut archive = zip::ZipArchive::new(reader).map_err(unreadable)?;
    for index in 0..archive.len() {
        unpacker.count_entry()?;
        let mut entry = archive.by_index(index).map_err(unreadable)?;
        let name = entry.name().to_string();
        let file_type = entry.unix_mode().map(|mode| mode & S_IFMT).unwrap_or(0);
        if entry.is_symlink() || file_type == S_IFLNK {
            return Err(ArchiveError::NotARegularFile {
                path: name,
                kind: "symbolic link",
            });
        }
        if entry.is_dir() {
            unpacker.make_dir(&name)?;
            continue;
        }
        if file_type != 0 && file_type != S_IFREG && file_type != S_IFDIR {
            return Err(ArchiveError::NotARegularFile {
                path: name,
                kind: "special file",
            });
        }
        unpacker.write_file(&name, &mut entry)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unsafe_names_are_rejected_and_safe_ones_normalised() {
        assert_eq!(safe_relative_path("./a//b.png").unwrap(), "a/b.png");
        assert!(safe_relative_path("/etc/passwd").is_err());
        assert!(safe_relative_path("frames/../../x").is_err());
        assert!(safe_relative_path("a\\b").is_err());
        assert!(safe_relative_path("./").is_err());
    }

    #[test]
    fn formats_are_sniffed_from_magic_bytes() {
        assert_eq!(
            ArchiveFormat::sniff(&[0x1f, 0x8b, 8]),
            Some(ArchiveFormat::TarGz)
        );
        assert_eq!(
            ArchiveFormat::sniff(b"PK\x03\x04xx"),
            Some(ArchiveFormat::Zip)
        );
        let mut tar = vec![0u8; 512];
        tar[257..262].copy_from_slice(b"ustar");
        assert_eq!(ArchiveFormat::sniff(&tar), Some(ArchiveFormat::Tar));
        assert_eq!(ArchiveFormat::sniff(b"RIFF...."), None);
        assert_eq!(
            ArchiveFormat::from_media_type("Application/Zip; foo=bar"),
            Some(ArchiveFormat::Zip)
        );
    }
}
