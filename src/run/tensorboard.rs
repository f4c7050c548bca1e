//! TensorBoard event files (`events.out.tfevents.*`) holding scalar and text summaries, written
//! without TensorFlow or protobuf crates: TFRecord framing (length, masked CRC-32C of the length, data,
//! masked CRC-32C of the data) around hand-encoded `Event`/`Summary` protobuf messages. Only what the
//! run logger needs: the `file_version` header event, one event per log step with many scalars, and
//! text (the run's hyper-parameters as a markdown table, shown by TensorBoard's text plugin).
//!
//! Field numbers (tensorflow/core/util/event.proto, framework/summary.proto, tensor.proto,
//! tensor_shape.proto): `Event { double wall_time = 1; int64 step = 2; string file_version = 3;
//! Summary summary = 5; }`, `Summary { repeated Value value = 1; }`, `Value { string tag = 1; float
//! simple_value = 2; TensorProto tensor = 8; SummaryMetadata metadata = 9; }`, `SummaryMetadata {
//! PluginData plugin_data = 1; }`, `PluginData { string plugin_name = 1; }`, `TensorProto { DataType
//! dtype = 1; TensorShapeProto tensor_shape = 2; repeated bytes string_val = 8; }` (`DT_STRING` = 7),
//! `TensorShapeProto { repeated Dim dim = 2; }`, `Dim { int64 size = 1; }`.

use std::fs::{File, OpenOptions};
use std::io::{BufReader, Read, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The version string TensorBoard expects in the first event of a file.
pub const FILE_VERSION: &str = "brain.Event:2";

/// Appends events to one event file.
pub struct EventWriter {
    file: File,
    path: PathBuf,
    len: u64,
}

impl EventWriter {
    /// Creates `dir/events.out.tfevents.<unix secs>.<host>.<pid>` and writes the header event.
    pub fn create(dir: &Path, wall_time: f64, host: &str) -> Result<Self> {
        let name = format!("events.out.tfevents.{}.{}.{}", wall_time as u64, host, std::process::id());
        let path = dir.join(name);
        let file = File::create(&path).map_err(|e| Error::io("creating", &path, e))?;
        let mut w = Self { file, path, len: 0 };
        w.write_event(&encode_event(wall_time, 0, EventWhat::FileVersion(FILE_VERSION)))?;
        Ok(w)
    }

    /// Reopens an existing event file, cut back to `len` bytes (a checkpoint's log offset, checked
    /// by [`record_problem`]).
    pub fn reopen(path: &Path, len: u64) -> Result<Self> {
        let file = OpenOptions::new().append(true).open(path).map_err(|e| Error::io("opening", path, e))?;
        file.set_len(len).map_err(|e| Error::io("truncating", path, e))?;
        Ok(Self { file, path: path.to_path_buf(), len })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Bytes written so far (the offset a checkpoint records).
    pub fn len(&self) -> u64 {
        self.len
    }

    /// Whether nothing has been written.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Writes one event holding a scalar summary per `(tag, value)`.
    pub fn scalars(&mut self, step: i64, wall_time: f64, values: &[(&str, f32)]) -> Result<()> {
        self.write_event(&encode_event(wall_time, step, EventWhat::Scalars(values)))
    }

    /// Writes one event holding `text` (markdown) under `tag`, as TensorBoard's text plugin reads it
    /// (`tag` gets the plugin's `/text_summary` suffix, as PyTorch's `add_text` does).
    pub fn text(&mut self, step: i64, wall_time: f64, tag: &str, text: &str) -> Result<()> {
        self.write_event(&encode_event(wall_time, step, EventWhat::Text(tag, text)))
    }

    /// Flushes file data to the disk.
    pub fn sync(&self) -> Result<()> {
        self.file.sync_data().map_err(|e| Error::io("syncing", &self.path, e))
    }

    fn write_event(&mut self, data: &[u8]) -> Result<()> {
        let record = frame(data);
        self.file.write_all(&record).map_err(|e| Error::io("writing", &self.path, e))?;
        self.len += record.len() as u64;
        Ok(())
    }
}

enum EventWhat<'a> {
    FileVersion(&'a str),
    Scalars(&'a [(&'a str, f32)]),
    Text(&'a str, &'a str),
}

fn encode_event(wall_time: f64, step: i64, what: EventWhat<'_>) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    out.push(0x09); // field 1, fixed64
    out.extend_from_slice(&wall_time.to_le_bytes());
    out.push(0x10); // field 2, varint
    varint(&mut out, step as u64);
    match what {
        EventWhat::FileVersion(v) => bytes_field(&mut out, 3, v.as_bytes()),
        EventWhat::Scalars(values) => {
            let mut summary = Vec::new();
            for (tag, value) in values {
                let mut v = Vec::with_capacity(tag.len() + 8);
                bytes_field(&mut v, 1, tag.as_bytes());
                v.push(0x15); // field 2, fixed32
                v.extend_from_slice(&value.to_le_bytes());
                bytes_field(&mut summary, 1, &v);
            }
            bytes_field(&mut out, 5, &summary);
        }
        EventWhat::Text(tag, text) => {
            let mut plugin = Vec::new();
            bytes_field(&mut plugin, 1, b"text");
            let mut metadata = Vec::new();
            bytes_field(&mut metadata, 1, &plugin);
            let mut dim = Vec::new();
            dim.push(0x08); // Dim field 1 (size), varint
            varint(&mut dim, 1);
            let mut shape = Vec::new();
            bytes_field(&mut shape, 2, &dim);
            let mut tensor = vec![0x08, 7]; // field 1 (dtype), varint: DT_STRING
            bytes_field(&mut tensor, 2, &shape);
            bytes_field(&mut tensor, 8, text.as_bytes());
            let mut v = Vec::new();
            bytes_field(&mut v, 1, format!("{tag}/text_summary").as_bytes());
            bytes_field(&mut v, 8, &tensor);
            bytes_field(&mut v, 9, &metadata);
            let mut summary = Vec::new();
            bytes_field(&mut summary, 1, &v);
            bytes_field(&mut out, 5, &summary);
        }
    }
    out
}

fn bytes_field(out: &mut Vec<u8>, field: u64, bytes: &[u8]) {
    varint(out, (field << 3) | 2);
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// What is wrong with cutting the event file at `path` back to `offset` bytes, if anything: past the
/// end, or not at the end of a record after the header (`file_version`) record. Walks the records'
/// framing from the start (each length's checksum checked), reading only their heads.
pub fn record_problem(path: &Path, offset: u64) -> Result<Option<String>> {
    let file = File::open(path).map_err(|e| Error::io("opening", path, e))?;
    let len = file.metadata().map_err(|e| Error::io("reading", path, e))?.len();
    if offset > len {
        return Ok(Some(format!("past its end ({len} bytes)")));
    }
    let mut reader = BufReader::new(file);
    let mut start = 0u64;
    loop {
        let (mut data_len, mut crc) = ([0u8; 8], [0u8; 4]);
        match reader.read_exact(&mut data_len).and_then(|()| reader.read_exact(&mut crc)) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                return Ok(Some(format!("past a record cut short at byte {start} ({len} bytes)")));
            }
            Err(e) => return Err(Error::io("reading", path, e)),
        }
        if masked_crc32c(&data_len).to_le_bytes() != crc {
            return Ok(Some(format!("past byte {start}, where no record starts (its length's checksum is wrong)")));
        }
        let data_len = u64::from_le_bytes(data_len);
        let end = start.saturating_add(12).saturating_add(data_len).saturating_add(4);
        if end == offset {
            return Ok(None);
        }
        if end > offset {
            let which = if start == 0 { "inside its header record" } else { "in the middle of a record" };
            return Ok(Some(format!("{which} (bytes {start} to {end} of {len})")));
        }
        reader.seek_relative((end - start - 12) as i64).map_err(|e| Error::io("reading", path, e))?;
        start = end;
    }
}

/// TFRecord framing of one record.
fn frame(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), bitwise table built at compile time.
pub fn crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut table = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 { 0x82F6_3B78 ^ (c >> 1) } else { c >> 1 };
                k += 1;
            }
            table[i] = c;
            i += 1;
        }
        table
    };
    let mut crc = !0u32;
    for &b in data {
        crc = TABLE[((crc ^ b as u32) & 0xFF) as usize] ^ (crc >> 8);
    }
    !crc
}

/// TFRecord's masked CRC: rotate right by 15 and add a constant.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    crc32c(data).rotate_right(15).wrapping_add(0xA282_EAD8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_standard_check_value() {
        // The CRC catalogue's check value for CRC-32/ISCSI over "123456789".
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn varint_encodes_multibyte_values() {
        let mut out = Vec::new();
        varint(&mut out, 300);
        assert_eq!(out, [0xAC, 0x02]);
    }
}
