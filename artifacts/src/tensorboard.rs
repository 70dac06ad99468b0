//! TensorBoard event files, written without TensorFlow: `Event` protobuf messages (the few that
//! `proto/tensorboard/event.proto` defines, with TensorFlow's field numbers) in TFRecord framing.
//!
//! A TFRecord is the data's length (u64, little-endian), the masked CRC-32C of those 8 bytes (u32 LE), the data,
//! and the masked CRC-32C of the data (u32 LE). A file starts with an event whose `file_version` is
//! `brain.Event:2`; TensorBoard reads every file under a run's folder whose name holds `tfevents`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use crate::events::{
    DataType, Event, Summary, SummaryMetadata, TensorProto, TensorShapeProto, event, summary, summary_metadata,
};
use prost::Message;

/// The CRC-32C of `data`, masked as TFRecord masks it (rotated right by 15 bits, plus a constant), so that a
/// CRC of data that holds CRCs stays well-distributed.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// `data` framed as one TFRecord.
pub fn tfrecord(data: &[u8]) -> Vec<u8> {
    let length = (data.len() as u64).to_le_bytes();
    let mut record = Vec::with_capacity(data.len() + 16);
    record.extend_from_slice(&length);
    record.extend_from_slice(&masked_crc32c(&length).to_le_bytes());
    record.extend_from_slice(data);
    record.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    record
}

/// A PNG with its size, for an image summary.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Png {
    /// The encoded file.
    pub bytes: Vec<u8>,
    /// Pixels across.
    pub width: u32,
    /// Pixels down.
    pub height: u32,
}

/// One event file being written; each call writes whole records and flushes, so that a TensorBoard reading the
/// file while it grows never sees half an event.
#[derive(Debug)]
pub struct EventWriter {
    file: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// A new file `events.out.tfevents.<seconds>.<host>.<pid>.<n>` in `dir` (made if missing), never one that
    /// exists, with its file-version event.
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let seconds = now().trunc() as u64;
        let host = nix::unistd::gethostname().map_or_else(|_| "localhost".into(), |h| h.to_string_lossy().into_owned());
        let pid = std::process::id();
        let mut n = 0u32;
        let (file, path) = loop {
            let path = dir.join(format!("events.out.tfevents.{seconds}.{host}.{pid}.{n}"));
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(file) => break (file, path),
                Err(error) if error.kind() == std::io::ErrorKind::AlreadyExists => n += 1,
                Err(error) => return Err(error),
            }
        };
        let mut writer = Self { file: BufWriter::new(file), path };
        writer.write(Event {
            wall_time: now(),
            step: 0,
            what: Some(event::What::FileVersion("brain.Event:2".into())),
        })?;
        Ok(writer)
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Scalars at `step`, one event holding them all.
    pub fn scalars(&mut self, step: u64, values: &[(String, f64)]) -> std::io::Result<()> {
        let value = values
            .iter()
            .map(|(tag, value)| summary::Value {
                tag: tag.clone(),
                metadata: None,
                value: Some(summary::value::Value::SimpleValue(*value as f32)),
            })
            .collect();
        self.summary(step, Summary { value })
    }

    /// Markdown `text` under `tag` at `step`, as TensorBoard's text plugin reads it (a string tensor).
    pub fn text(&mut self, tag: &str, step: u64, text: &str) -> std::io::Result<()> {
        let tensor = TensorProto {
            dtype: DataType::DtString as i32,
            tensor_shape: Some(TensorShapeProto { dim: Vec::new() }),
            string_val: vec![text.as_bytes().to_vec()],
        };
        let metadata = SummaryMetadata {
            plugin_data: Some(summary_metadata::PluginData { plugin_name: "text".into(), content: Default::default() }),
        };
        let value = summary::Value {
            tag: tag.to_owned(),
            metadata: Some(metadata),
            value: Some(summary::value::Value::Tensor(tensor)),
        };
        self.summary(step, Summary { value: vec![value] })
    }

    /// An RGB image under `tag` at `step`.
    pub fn image(&mut self, tag: &str, step: u64, png: &Png) -> std::io::Result<()> {
        let image = summary::Image {
            height: png.height as i32,
            width: png.width as i32,
            colorspace: 3,
            encoded_image_string: png.bytes.clone(),
        };
        let value =
            summary::Value { tag: tag.to_owned(), metadata: None, value: Some(summary::value::Value::Image(image)) };
        self.summary(step, Summary { value: vec![value] })
    }

    fn summary(&mut self, step: u64, summary: Summary) -> std::io::Result<()> {
        let step = i64::try_from(step).unwrap_or(i64::MAX);
        self.write(Event { wall_time: now(), step, what: Some(event::What::Summary(summary)) })
    }

    fn write(&mut self, event: Event) -> std::io::Result<()> {
        self.file.write_all(&tfrecord(&event.encode_to_vec()))?;
        self.file.flush()
    }
}

/// Seconds since the Unix epoch.
fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_and_its_mask_are_the_published_values() {
        // The CRC-32C check value (RFC 3720's polynomial) of "123456789".
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        // Masked by hand: 0xE3069283 rotated right by 15 is 0x2507C60D; plus 0xA282EAD8 is 0xC78AB0E5.
        assert_eq!(masked_crc32c(b"123456789"), 0xC78A_B0E5);
    }

    #[test]
    fn a_record_is_length_crc_data_crc() {
        // A hand-computed record of the 3 bytes "abc": length 3 as u64 LE, the masked CRC-32C of those 8 bytes,
        // the data, the masked CRC-32C of the data. CRC-32C(03 00 00 00 00 00 00 00) = 0x576C35E3, rotated
        // right by 15 0x6BC6AED8, masked 0x0E4999B0; CRC-32C("abc") = 0x364B3FB7, rotated 0x7F6E6C96, masked
        // 0x21F1576E (a bitwise CRC by hand, and TensorBoard's own `masked_crc32c` agrees: python/tests).
        let record = tfrecord(b"abc");
        let mut expected = vec![3, 0, 0, 0, 0, 0, 0, 0];
        expected.extend_from_slice(&0x0E49_99B0u32.to_le_bytes());
        expected.extend_from_slice(b"abc");
        expected.extend_from_slice(&0x21F1_576Eu32.to_le_bytes());
        assert_eq!(record, expected);
    }

    #[test]
    fn a_file_starts_with_the_version_and_holds_whole_records() {
        let dir = tempfile::tempdir().unwrap();
        let mut writer = EventWriter::create(dir.path()).unwrap();
        writer.scalars(3, &[("charts/x".into(), 1.5)]).unwrap();
        writer.text("config", 3, "hello").unwrap();
        let second = EventWriter::create(dir.path()).unwrap();
        assert_ne!(writer.path(), second.path(), "a second writer never reuses a file");
        let bytes = std::fs::read(writer.path()).unwrap();
        let mut events = Vec::new();
        let mut rest = &bytes[..];
        while !rest.is_empty() {
            let length = u64::from_le_bytes(rest[..8].try_into().unwrap()) as usize;
            assert_eq!(u32::from_le_bytes(rest[8..12].try_into().unwrap()), masked_crc32c(&rest[..8]));
            let data = &rest[12..12 + length];
            assert_eq!(u32::from_le_bytes(rest[12 + length..16 + length].try_into().unwrap()), masked_crc32c(data));
            events.push(Event::decode(data).unwrap());
            rest = &rest[16 + length..];
        }
        assert_eq!(events.len(), 3);
        assert_eq!(events[0].what, Some(event::What::FileVersion("brain.Event:2".into())));
        assert_eq!(events[1].step, 3);
        let Some(event::What::Summary(summary)) = &events[1].what else { panic!("a summary") };
        assert_eq!(summary.value[0].value, Some(summary::value::Value::SimpleValue(1.5)));
    }
}
