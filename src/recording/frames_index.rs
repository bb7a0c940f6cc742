//! `frames.csv`: a header `timestamp,file`, then one row per camera frame. A frame's index is
//! its 0-based row number after the header; rows need not be sorted by time (the contract
//! does not ask it), but every timestamp must be a finite number and every path safe.

use super::archive::safe_relative_path;

/// One row of the frame index.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRow {
    pub index: usize,
    /// 1-based line in frames.csv (the header is line 1).
    pub line: usize,
    /// Middle of the exposure, seconds.
    pub timestamp: f64,
    /// Relative to the bundle root, normalised.
    pub file: String,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FramesIndexError {
    #[error("line 1: the header must be `timestamp,file`, found {found:?}")]
    Header { found: String },
    #[error("line {line}: field `{field}`: {message}")]
    Row {
        line: usize,
        field: &'static str,
        message: String,
    },
    #[error("line {line}: {message}")]
    Syntax { line: usize, message: String },
    #[error("the index lists no frames")]
    Empty,
}

impl FramesIndexError {
    pub fn line(&self) -> Option<usize> {
        match self {
            Self::Header { .. } => Some(1),
            Self::Row { line, .. } | Self::Syntax { line, .. } => Some(*line),
            Self::Empty => None,
        }
    }

    pub fn field(&self) -> Option<&'static str> {
        match self {
            Self::Row { field, .. } => Some(field),
            Self::Header { .. } | Self::Syntax { .. } | Self::Empty => None,
        }
    }
}

/// Parses the index; rows are returned in file order.
pub fn parse_frames_csv(bytes: &[u8]) -> Result<Vec<FrameRow>, FramesIndexError> {
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(bytes);
    let mut rows = Vec::new();
    let mut header_seen = false;
    for record in reader.records() {
        let record = record.map_err(|e| FramesIndexError::Syntax {
            line: e.position().map_or(0, |p| p.line() as usize),
            message: e.to_string(),
        })?;
        let line = record.position().map_or(0, |p| p.line() as usize);
        if !header_seen {
            let fields: Vec<&str> = record.iter().collect();
            if fields != ["timestamp", "file"] {
                return Err(FramesIndexError::Header {
                    found: fields.join(","),
                });
            }
            header_seen = true;
            continue;
        }
        if record.len() != 2 {
            return Err(FramesIndexError::Syntax {
                line,
                message: format!("expected 2 fields `timestamp,file`, found {}", record.len()),
            });
        }
        let raw_t = &record[0];
        let timestamp = raw_t
            .parse::<f64>()
            .ok()
            .filter(|t| t.is_finite())
            .ok_or_else(|| FramesIndexError::Row {
                line,
                field: "timestamp",
                message: format!("not a finite number: {raw_t:?}"),
            })?;
        let file = safe_relative_path(&record[1]).map_err(|reason| FramesIndexError::Row {
            line,
            field: "file",
            message: format!("{:?}: {reason}", &record[1]),
        })?;
        rows.push(FrameRow {
            index: rows.len(),
            line,
            timestamp,
            file,
        });
    }
    if !header_seen {
        return Err(FramesIndexError::Header {
            found: String::new(),
        });
    }
    if rows.is_empty() {
        return Err(FramesIndexError::Empty);
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_keep_file_order_and_lines() {
        let rows =
            parse_frames_csv(b"timestamp,file\n10.5,frames/b.png\n10.0, ./frames/a.png\n").unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!((rows[1].index, rows[1].line), (1, 3));
        assert_eq!(rows[1].file, "frames/a.png");
        assert_eq!(rows[0].timestamp, 10.5);
    }

    #[test]
    fn bad_rows_name_line_and_field() {
        let e = parse_frames_csv(b"timestamp,file\n1.0,a.png\nnan,b.png\n").unwrap_err();
        assert_eq!((e.line(), e.field()), (Some(3), Some("timestamp")));
        let e = parse_frames_csv(b"timestamp,file\n1.0,../a.png\n").unwrap_err();
        assert_eq!((e.line(), e.field()), (Some(2), Some("file")));
        let e = parse_frames_csv(b"time,path\n1.0,a.png\n").unwrap_err();
        assert_eq!(e.line(), Some(1));
        assert_eq!(
            parse_frames_csv(b"timestamp,file\n"),
            Err(FramesIndexError::Empty)
        );
    }
}
