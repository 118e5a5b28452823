//! TensorBoard event files: every metric event as a scalar summary, readable by TensorBoard and
//! anything else that reads `tf.Event` records.
//!
//! # File
//! `DIR/events.out.tfevents.<unix seconds>.<host>`, a sequence of TFRecords:
//!
//! ```text
//! u64 length (little endian) · u32 masked CRC32C of those 8 bytes · length bytes of data ·
//! u32 masked CRC32C of the data
//! ```
//!
//! with `masked(c) = ((c >> 15) | (c << 17)) + 0xa282ead8` (wrapping), CRC32C = Castagnoli. The
//! data of each record is a serialized `tensorflow.Event` ([`proto::Event`], field numbers as in
//! TensorFlow's `event.proto`: wall_time 1, step 2, file_version 3, summary 5, session_log 7):
//! the first one carries
//! `file_version = "brain.Event:2"`; every metric event is one `Event` with `wall_time` (Unix
//! seconds), `step` (the run's update count) and a `Summary` holding one value `tag` = the metric
//! key (`eval/success_rate`, …), `simple_value` = the value as f32 (NaN stays NaN).
//! [`EventWriter::session_start`] writes a `SessionLog` START at a step: TensorBoard then drops
//! the events at and after that step that earlier files hold (what a resumed run measures anew;
//! [`TensorBoardSink::create`] puts it just after the checkpoint's step).
//!
//! Records are flushed after every [`MetricSink::record`], so a reader sees whole records.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use prost::Message;

use crate::error::{LearnerError, Result};
use crate::train::{MetricEvent, MetricSink};

/// The `tf.Event` messages this writer uses (field numbers as in TensorFlow's `event.proto` and
/// `summary.proto`; the fields not listed are never written).
pub mod proto {
    /// `tensorflow.Event`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Event {
        /// Unix seconds.
        #[prost(double, tag = "1")]
        pub wall_time: f64,
        #[prost(int64, tag = "2")]
        pub step: i64,
        #[prost(oneof = "What", tags = "3, 5, 7")]
        pub what: Option<What>,
    }

    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum What {
        /// `brain.Event:2` in the first event of a file.
        #[prost(string, tag = "3")]
        FileVersion(String),
        #[prost(message, tag = "5")]
        Summary(Summary),
        #[prost(message, tag = "7")]
        SessionLog(SessionLog),
    }

    /// `tensorflow.Summary`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Summary {
        #[prost(message, repeated, tag = "1")]
        pub value: Vec<Value>,
    }

    /// `tensorflow.Summary.Value` (scalars only). `simple_value` is a member of a oneof there,
    /// so it must be written even when it is 0 (hence optional: present means set).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Value {
        #[prost(string, tag = "1")]
        pub tag: String,
        #[prost(float, optional, tag = "2")]
        pub simple_value: Option<f32>,
    }

    /// `tensorflow.SessionLog`; status 1 = START.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct SessionLog {
        #[prost(int32, tag = "1")]
        pub status: i32,
        #[prost(string, tag = "3")]
        pub msg: String,
    }

    /// `SessionLog.status` START.
    pub const SESSION_START: i32 = 1;
}

/// The file version TensorBoard expects in a file's first event.
pub const FILE_VERSION: &str = "brain.Event:2";
/// The prefix of every event file name.
pub const FILE_PREFIX: &str = "events.out.tfevents.";

/// The masked CRC32C TFRecord framing uses.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let c = crc32c::crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// One TFRecord: length, masked CRC of the length, data, masked CRC of the data.
pub fn frame(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

/// Splits a TFRecord file into its records' data, checking every length and CRC. A truncated or
/// corrupt file is an error that says at which byte.
pub fn read_records(bytes: &[u8]) -> Result<Vec<Vec<u8>>> {
    let bad =
        |at: usize, what: &str| LearnerError::Invalid(format!("TFRecord at byte {at}: {what}"));
    let mut out = vec![];
    let mut at = 0;
    while at < bytes.len() {
        let head = bytes
            .get(at..at + 12)
            .ok_or_else(|| bad(at, "truncated header"))?;
        let (len_bytes, len_crc) = head.split_at(8);
        if u32::from_le_bytes(len_crc.try_into().expect("4 bytes")) != masked_crc32c(len_bytes) {
            return Err(bad(at, "length CRC mismatch"));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes"));
        let len = usize::try_from(len).map_err(|_| bad(at, "length too large"))?;
        let start = at + 12;
        let end = start
            .checked_add(len)
            .filter(|&e| e.checked_add(4).is_some_and(|x| x <= bytes.len()))
            .ok_or_else(|| bad(at, "truncated data"))?;
        let data = &bytes[start..end];
        let crc = u32::from_le_bytes(bytes[end..end + 4].try_into().expect("4 bytes"));
        if crc != masked_crc32c(data) {
            return Err(bad(at, "data CRC mismatch"));
        }
        out.push(data.to_vec());
        at = end + 4;
    }
    Ok(out)
}

/// Decodes every event of a TensorBoard file.
pub fn read_events(path: &Path) -> Result<Vec<proto::Event>> {
    let bytes = std::fs::read(path).map_err(|source| LearnerError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    read_records(&bytes)?
        .iter()
        .map(|r| {
            proto::Event::decode(r.as_slice()).map_err(|e| LearnerError::BadFile {
                path: path.to_path_buf(),
                message: format!("not a tf.Event: {e}"),
            })
        })
        .collect()
}

/// Seconds since the Unix epoch, now.
pub fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// This machine's name for file names (`HOSTNAME`, else the kernel's, else `localhost`), with
/// anything but `[A-Za-z0-9._-]` replaced.
fn host_name() -> String {
    let raw = std::env::var("HOSTNAME")
        .ok()
        .filter(|h| !h.trim().is_empty())
        .or_else(|| std::fs::read_to_string("/proc/sys/kernel/hostname").ok())
        .unwrap_or_default();
    let clean: String = raw
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') {
                c
            } else {
                '_'
            }
        })
        .collect();
    if clean.is_empty() {
        "localhost".into()
    } else {
        clean
    }
}

/// The event files in `dir`, oldest name first.
pub fn event_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(FILE_PREFIX))
        })
        .collect();
    files.sort();
    files
}

/// Appends events to one new event file.
pub struct EventWriter {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
}

impl EventWriter {
    /// Creates `dir/events.out.tfevents.<now>.<host>` (a new name if that exists) and writes the
    /// file-version event.
    pub fn create(dir: &Path) -> Result<EventWriter> {
        let io = |path: &Path, source| LearnerError::Io {
            path: path.to_path_buf(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        let now = unix_now();
        let host = host_name();
        let mut path = dir.join(format!("{FILE_PREFIX}{}.{host}", now as u64));
        let mut k = 1;
        while path.exists() {
            path = dir.join(format!("{FILE_PREFIX}{}.{host}.{k}", now as u64));
            k += 1;
        }
        let file = std::fs::OpenOptions::new()
            .create_new(true)
            .write(true)
            .open(&path)
            .map_err(|e| io(&path, e))?;
        let mut w = EventWriter {
            file: std::io::BufWriter::new(file),
            path,
        };
        w.write(&proto::Event {
            wall_time: now,
            step: 0,
            what: Some(proto::What::FileVersion(FILE_VERSION.into())),
        })?;
        w.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one event (buffered until [`EventWriter::flush`]).
    pub fn write(&mut self, event: &proto::Event) -> Result<()> {
        let record = frame(&event.encode_to_vec());
        self.file
            .write_all(&record)
            .map_err(|source| LearnerError::Io {
                path: self.path.clone(),
                source,
            })
    }

    /// Appends one scalar summary.
    pub fn scalar(&mut self, tag: &str, step: u64, wall_time: f64, value: f64) -> Result<()> {
        self.write(&proto::Event {
            wall_time,
            step: step.min(i64::MAX as u64) as i64,
            what: Some(proto::What::Summary(proto::Summary {
                value: vec![proto::Value {
                    tag: tag.to_string(),
                    simple_value: Some(value as f32),
                }],
            })),
        })
    }

    /// Appends a SessionLog START at `step` (a resumed run: TensorBoard drops older files'
    /// events at and after `step`).
    pub fn session_start(&mut self, step: u64, wall_time: f64) -> Result<()> {
        self.write(&proto::Event {
            wall_time,
            step: step.min(i64::MAX as u64) as i64,
            what: Some(proto::What::SessionLog(proto::SessionLog {
                status: proto::SESSION_START,
                msg: format!("resumed at step {step}"),
            })),
        })
    }

    pub fn flush(&mut self) -> Result<()> {
        self.file.flush().map_err(|source| LearnerError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

/// A [`MetricSink`] that writes every event as a scalar with the current wall time.
pub struct TensorBoardSink {
    writer: EventWriter,
}

impl TensorBoardSink {
    /// A new event file in `dir`; with `resumed_at` (the step of the checkpoint a run resumes
    /// from), starts it with a SessionLog START at the step after it, so TensorBoard drops the
    /// earlier files' events measured after the checkpoint and keeps those up to it (a
    /// checkpoint at step N is written after step N's events).
    pub fn create(dir: &Path, resumed_at: Option<u64>) -> Result<TensorBoardSink> {
        let mut writer = EventWriter::create(dir)?;
        if let Some(step) = resumed_at {
            writer.session_start(step.saturating_add(1), unix_now())?;
            writer.flush()?;
        }
        Ok(TensorBoardSink { writer })
    }

    /// A sink on an open writer.
    pub fn from_writer(writer: EventWriter) -> TensorBoardSink {
        TensorBoardSink { writer }
    }

    pub fn path(&self) -> &Path {
        self.writer.path()
    }
}

impl MetricSink for TensorBoardSink {
    fn record(&mut self, events: &[MetricEvent]) -> Result<()> {
        let now = unix_now();
        for e in events {
            self.writer.scalar(&e.key, e.step, now, e.value)?;
        }
        self.writer.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_crc_matches_known_values() {
        // CRC32C("123456789") = 0xE3069283 (the standard check value).
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        // masked = rotr(c, 15) + 0xa282ead8, worked out by hand for that value.
        assert_eq!(masked_crc32c(b"123456789"), 0xC78A_B0E5);
        // TensorFlow's record of an empty payload: length 0 → its masked CRC.
        let empty = frame(b"");
        assert_eq!(empty.len(), 16);
        assert_eq!(read_records(&empty).unwrap(), vec![Vec::<u8>::new()]);
    }

    #[test]
    fn files_decode_to_the_events_written_and_corruption_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let mut sink = TensorBoardSink::create(dir.path(), Some(20)).unwrap();
        let events = vec![
            MetricEvent {
                key: "train/bc_loss".into(),
                value: 0.25,
                step: 30,
                time: 1.0,
            },
            MetricEvent {
                key: "eval/success_rate".into(),
                value: f64::NAN,
                step: 40,
                time: 2.0,
            },
            // 0 is written too: TensorBoard ignores a Value without simple_value.
            MetricEvent {
                key: "eval/phi_mae".into(),
                value: 0.0,
                step: 40,
                time: 2.0,
            },
        ];
        sink.record(&events).unwrap();
        let files = event_files(dir.path());
        assert_eq!(files, vec![sink.path().to_path_buf()]);
        let name = files[0].file_name().unwrap().to_str().unwrap().to_string();
        assert!(name.starts_with(FILE_PREFIX), "{name}");
        let decoded = read_events(&files[0]).unwrap();
        assert_eq!(decoded.len(), 5);
        assert_eq!(
            decoded[0].what,
            Some(proto::What::FileVersion(FILE_VERSION.into()))
        );
        assert!(matches!(
            &decoded[1].what,
            Some(proto::What::SessionLog(s)) if s.status == proto::SESSION_START
        ));
        assert_eq!(decoded[1].step, 21);
        let scalar = |e: &proto::Event| match &e.what {
            Some(proto::What::Summary(s)) if s.value.len() == 1 => (
                s.value[0].tag.clone(),
                s.value[0].simple_value.expect("always written"),
                e.step,
            ),
            other => panic!("not a scalar: {other:?}"),
        };
        assert_eq!(scalar(&decoded[2]), ("train/bc_loss".into(), 0.25, 30));
        let (tag, v, step) = scalar(&decoded[3]);
        assert_eq!((tag.as_str(), step), ("eval/success_rate", 40));
        assert!(v.is_nan());
        assert_eq!(scalar(&decoded[4]), ("eval/phi_mae".into(), 0.0, 40));
        assert!(decoded.iter().all(|e| e.wall_time > 1.0e9));
        // A flipped byte or a cut file is an error naming the place.
        let mut bytes = std::fs::read(&files[0]).unwrap();
        let last = bytes.len() - 6;
        bytes[last] ^= 0x40;
        assert!(read_records(&bytes)
            .unwrap_err()
            .to_string()
            .contains("CRC"));
        let cut = std::fs::read(&files[0]).unwrap();
        assert!(read_records(&cut[..cut.len() - 3])
            .unwrap_err()
            .to_string()
            .contains("truncated"));
    }
}
