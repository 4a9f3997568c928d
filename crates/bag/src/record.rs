//! Recordings of the wire in MCAP: every sample on its key as the channel
//! topic, message encoding `json` with a JSON Schema per payload kind, log
//! time = receive time, publish time = the payload's `t` where it has one
//! (the twin's clock); chunked and zstd-compressed. A chunk is finished at
//! least every second, so a recorder killed without warning leaves a file
//! readable up to its last complete chunk.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::time::{Duration, Instant};

/// What a recording could not do, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("creating {file}")]
    Create {
        file: String,
        source: std::io::Error,
    },
    #[error("writing {file}")]
    Write {
        file: String,
        source: mcap::McapError,
    },
    #[error("reading {file}")]
    Read {
        file: String,
        source: std::io::Error,
    },
    #[error("{file}: not a readable MCAP recording")]
    Mcap {
        file: String,
        source: mcap::McapError,
    },
}

/// The schema (name, text) of a key's payload, by the whole key (None: the
/// `auvtwin/json` schema of any JSON).
pub type SchemaFor = fn(&str) -> Option<(String, String)>;

/// Counts of one recording.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RecordSummary {
    pub file: String,
    pub messages: u64,
    /// Samples per key.
    pub per_key: BTreeMap<String, u64>,
    /// Payloads that are not a JSON object (not written).
    pub not_json: u64,
    pub chunks_flushed: u64,
    /// Samples the recorder could not keep up with (its queue full: the
    /// disk slower than the wire for longer than the queue holds), dropped
    /// and counted rather than held in memory without bound.
    #[serde(default)]
    pub dropped: u64,
}

/// A recording being written.
pub struct Recorder {
    file: String,
    writer: mcap::Writer<BufWriter<File>>,
    schema_for: SchemaFor,
    schemas: HashMap<String, u16>,
    channels: HashMap<String, u16>,
    sequence: u32,
    last_flush: Instant,
    flush_every: Duration,
    summary: RecordSummary,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("file", &self.file)
            .field("messages", &self.summary.messages)
            .finish_non_exhaustive()
    }
}

#[derive(serde::Deserialize)]
struct Stamp {
    t: Option<f64>,
}

impl Recorder {
    /// Creates `path` (an existing file is refused, never truncated);
    /// `schema_for(key)` gives each key's schema.
    pub fn create(path: &Path, schema_for: SchemaFor) -> Result<Recorder, RecordError> {
        let file = path.display().to_string();
        let f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|source| RecordError::Create {
                file: file.clone(),
                source,
            })?;
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // zstd's fastest level: the wire's JSON still compresses ~10x.
            .compression_level(1)
            .compression_threads(0)
            .profile("")
            .library(concat!("auvtwin ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(1 << 20, f))
            .map_err(|source| RecordError::Write {
                file: file.clone(),
                source,
            })?;
        Ok(Recorder {
            summary: RecordSummary {
                file: file.clone(),
                ..RecordSummary::default()
            },
            file,
            writer,
            schema_for,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequence: 0,
            last_flush: Instant::now(),
            flush_every: Duration::from_secs(1),
        })
    }

    fn err(&self) -> impl Fn(mcap::McapError) -> RecordError + '_ {
        |source| RecordError::Write {
            file: self.file.clone(),
            source,
        }
    }

    fn channel(&mut self, key: &str) -> Result<u16, RecordError> {
        if let Some(&id) = self.channels.get(key) {
            return Ok(id);
        }
        let (name, text) = (self.schema_for)(key).unwrap_or_else(|| {
            (
                "auvtwin/json".to_string(),
                r#"{"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "auvtwin/json"}"#
                    .to_string(),
            )
        });
        let schema = match self.schemas.get(&name) {
            Some(&id) => id,
            None => {
                let id = self
                    .writer
                    .add_schema(&name, "jsonschema", text.as_bytes())
                    .map_err(self.err())?;
                self.schemas.insert(name, id);
                id
            }
        };
        let id = self
            .writer
            .add_channel(schema, key, "json", &BTreeMap::new())
            .map_err(self.err())?;
        self.channels.insert(key.to_string(), id);
        Ok(id)
    }

    /// Writes one sample received at `log_time_ns` (Unix time). A payload
    /// that is not a JSON object is counted, not written.
    pub fn write(
        &mut self,
        key: &str,
        payload: &[u8],
        log_time_ns: u64,
    ) -> Result<(), RecordError> {
        let publish_time = match serde_json::from_slice::<Stamp>(payload) {
            Ok(Stamp { t: Some(t) }) if t.is_finite() && t >= 0.0 => (t * 1e9).round() as u64,
            Ok(_) => log_time_ns,
            Err(_) => {
                self.summary.not_json += 1;
                return Ok(());
            }
        };
        let channel_id = self.channel(key)?;
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time,
        };
        self.writer
            .write_to_known_channel(&header, payload)
            .map_err(self.err())?;
        self.summary.messages += 1;
        *self.summary.per_key.entry(key.to_string()).or_insert(0) += 1;
        if self.last_flush.elapsed() >= self.flush_every {
            self.flush()?;
        }
        Ok(())
    }

    /// Flushes if the last flush is a second old or more (for a quiet wire:
    /// call it now and then).
    pub fn flush_due(&mut self) -> Result<(), RecordError> {
        if self.last_flush.elapsed() >= self.flush_every {
            self.flush()?;
        }
        Ok(())
    }

    /// Finishes the current chunk and flushes it to the file.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush().map_err(self.err())?;
        self.last_flush = Instant::now();
        self.summary.chunks_flushed += 1;
        Ok(())
    }

    /// Writes the summary and the footer and flushes the file to the disk:
    /// the file is complete.
    pub fn finish(mut self) -> Result<RecordSummary, RecordError> {
        self.writer.finish().map_err(self.err())?;
        let io = |e| RecordError::Write {
            file: self.file.clone(),
            source: mcap::McapError::Io(e),
        };
        let inner = self.writer.into_inner();
        let f = inner.into_inner().map_err(|e| io(e.into_error()))?;
        f.sync_all().map_err(io)?;
        Ok(self.summary)
    }
}

/// One recorded sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    pub key: String,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Vec<u8>,
}

/// Reads every message of a recording in file order (a file cut short
/// reads up to its last complete chunk; `cut_short` tells).
pub fn read_recording(path: &Path) -> Result<(Vec<Recorded>, bool), RecordError> {
    let file = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| RecordError::Read {
        file: file.clone(),
        source,
    })?;
    let stream =
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|source| RecordError::Mcap {
            file: file.clone(),
            source,
        })?;
    let mut out = Vec::new();
    let mut cut_short = false;
    for m in stream {
        match m {
            Ok(m) => out.push(Recorded {
                key: m.channel.topic.clone(),
                log_time: m.log_time,
                publish_time: m.publish_time,
                data: m.data.into_owned(),
            }),
            Err(mcap::McapError::UnexpectedEof | mcap::McapError::UnexpectedEoc) => {
                cut_short = true;
                break;
            }
            Err(source) => return Err(RecordError::Mcap { file, source }),
        }
    }
    Ok((out, cut_short))
}
