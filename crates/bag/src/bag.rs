//! The series of `TOPIC:FIELD`s in a ROS 2 bag.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::str::FromStr;

use crate::ros2msg::{FieldPath, MsgDefs, MsgError};

/// What a bag cannot give, naming the file, the topic and the field.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("reading {file}")]
    Io {
        file: String,
        source: std::io::Error,
    },
    #[error("{path}: {why}")]
    NotABag { path: String, why: String },
    #[error("{file}: not a readable MCAP file")]
    Mcap {
        file: String,
        source: mcap::McapError,
    },
    #[error("`{spec}`: {why}")]
    Spec { spec: String, why: String },
    #[error("{file}: topic {topic} is not in the bag (its topics: {})", if available.is_empty() { "none".to_string() } else { available.join(", ") })]
    NoTopic {
        file: String,
        topic: String,
        available: Vec<String>,
    },
    #[error("{file}: topic {topic} has schema encoding `{encoding}` (type {ty}); only `ros2msg` is supported")]
    SchemaEncoding {
        file: String,
        topic: String,
        ty: String,
        encoding: String,
    },
    #[error("{file}: topic {topic} has message encoding `{encoding}`; only `cdr` is supported")]
    MessageEncoding {
        file: String,
        topic: String,
        encoding: String,
    },
    #[error("{file}: topic {topic} has type {ty}, whose definition the bag does not carry and auvtwin does not know: give it with --msgdef {ty}=FILE (the type's .msg text, then each type it uses after a `===` line and `MSG: pkg/Type`)")]
    NoDefinition {
        file: String,
        topic: String,
        ty: String,
    },
    #[error("{file}: not a readable rosbag2 sqlite3 file")]
    Sqlite {
        file: String,
        source: rusqlite::Error,
    },
    #[error("{file}: topic {topic} ({ty})")]
    Definition {
        file: String,
        topic: String,
        ty: String,
        source: Box<MsgError>,
    },
    #[error("{file}: topic {topic} ({ty}), field `{field}`")]
    Field {
        file: String,
        topic: String,
        ty: String,
        field: String,
        source: Box<MsgError>,
    },
    #[error("{file}: topic {topic}, message {index} (log time {log_time} ns)")]
    Decode {
        file: String,
        topic: String,
        index: u64,
        log_time: u64,
        source: Box<MsgError>,
    },
    #[error("{file}: topic {topic}, field `{field}` is {value} at t = {t} s")]
    NotFinite {
        file: String,
        topic: String,
        field: String,
        t: f64,
        value: f64,
    },
}

/// `TOPIC:FIELD`: a numeric field of a topic's messages.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicField {
    pub topic: String,
    pub field: String,
}

impl FromStr for TopicField {
    type Err = BagError;
    fn from_str(s: &str) -> Result<Self, BagError> {
        let bad = |why: &str| BagError::Spec {
            spec: s.to_string(),
            why: why.to_string(),
        };
        let (topic, field) = s
            .split_once(':')
            .ok_or_else(|| bad("expected TOPIC:FIELD, e.g. /odom:twist.twist.linear.x"))?;
        if topic.is_empty() || field.is_empty() {
            return Err(bad("expected TOPIC:FIELD, e.g. /odom:twist.twist.linear.x"));
        }
        Ok(TopicField {
            topic: topic.to_string(),
            field: field.to_string(),
        })
    }
}

impl std::fmt::Display for TopicField {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.topic, self.field)
    }
}

/// Which clock stamps a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TimeSource {
    /// `header.stamp` where the message has a `std_msgs/Header header`,
    /// else the log time.
    #[default]
    Header,
    /// Always the log time (when the recorder received it).
    Log,
}

impl FromStr for TimeSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "header" => Ok(TimeSource::Header),
            "log" => Ok(TimeSource::Log),
            _ => Err(format!("unknown time source `{s}` (header, log)")),
        }
    }
}

/// One field's samples, sorted by time (seconds).
#[derive(Debug, Clone, Default)]
pub struct Series {
    pub ty: String,
    pub t: Vec<f64>,
    pub x: Vec<f64>,
    /// Whether the times came from `header.stamp`.
    pub header_time: bool,
}

/// How a bag is read.
#[derive(Debug, Clone, Default)]
pub struct BagOptions {
    pub time: TimeSource,
    /// Definitions of types the bag carries none of (`--msgdef
    /// TYPE=FILE`), by type name (`pkg/msg/Type`), used before the
    /// built-in ones ([`crate::builtin_types`]).
    pub msgdefs: BTreeMap<String, String>,
}

/// How a bag's files store their messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    Mcap,
    /// rosbag2's `.db3` files (the default storage up to Humble).
    Sqlite3,
}

/// The files of a bag and their storage: the file itself (`.mcap` or
/// `.db3`), or a rosbag2 folder's files, as its `metadata.yaml` lists them
/// (versions 4 to 9), else its `.mcap` or `.db3` files in name order (the
/// order rosbag2 splits them in).
pub fn bag_files(path: &Path) -> Result<(Storage, Vec<PathBuf>), BagError> {
    let name = path.display().to_string();
    let io = |source| BagError::Io {
        file: name.clone(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_dir() {
        let storage = match path.extension().and_then(|e| e.to_str()) {
            Some("db3") => Storage::Sqlite3,
            _ => Storage::Mcap,
        };
        return Ok((storage, vec![path.to_path_buf()]));
    }
    let listed = path.join("metadata.yaml");
    if listed.exists() {
        return metadata_files(path, &listed);
    }
    let entries = std::fs::read_dir(path).map_err(io)?;
    let files: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    for (ext, storage) in [("mcap", Storage::Mcap), ("db3", Storage::Sqlite3)] {
        let mut of: Vec<PathBuf> = (files.iter())
            .filter(|p| p.extension().is_some_and(|e| e == ext))
            .cloned()
            .collect();
        if !of.is_empty() {
            of.sort();
            return Ok((storage, of));
        }
    }
    Err(BagError::NotABag {
        path: name,
        why: "a folder with neither metadata.yaml nor .mcap or .db3 files".into(),
    })
}

/// The storage and files a rosbag2 `metadata.yaml` names.
fn metadata_files(dir: &Path, file: &Path) -> Result<(Storage, Vec<PathBuf>), BagError> {
    let name = file.display().to_string();
    let bad = |why: String| BagError::NotABag {
        path: name.clone(),
        why,
    };
    let text = std::fs::read_to_string(file).map_err(|source| BagError::Io {
        file: name.clone(),
        source,
    })?;
    let doc: serde_yaml::Value =
        serde_yaml::from_str(&text).map_err(|e| bad(format!("not YAML: {e}")))?;
    let info = &doc["rosbag2_bagfile_information"];
    let version = info["version"].as_u64().unwrap_or(0);
    if !(4..=9).contains(&version) {
        return Err(bad(format!(
            "metadata version {version}; versions 4 to 9 are read"
        )));
    }
    let storage = match info["storage_identifier"].as_str() {
        Some("mcap") => Storage::Mcap,
        Some("sqlite3") => Storage::Sqlite3,
        other => {
            return Err(bad(format!(
                "storage `{}`; mcap and sqlite3 are read",
                other.unwrap_or("(none)")
            )))
        }
    };
    let files: Vec<PathBuf> = info["relative_file_paths"]
        .as_sequence()
        .map(|s| {
            s.iter()
                .filter_map(|p| p.as_str())
                .map(|p| dir.join(p))
                .collect()
        })
        .unwrap_or_default();
    if files.is_empty() {
        return Err(bad("lists no files (relative_file_paths)".into()));
    }
    if let Some(c) = info["compression_mode"].as_str().filter(|c| !c.is_empty()) {
        return Err(bad(format!(
            "compressed ({c}); decompress it first (ros2 bag decompress)"
        )));
    }
    Ok((storage, files))
}

/// A topic of a bag file, as its storage describes it.
pub(crate) struct Channel {
    pub topic: String,
    pub ty: String,
    pub message_encoding: String,
    /// The definition the file carries, with its encoding.
    pub schema: Option<(String, String)>,
}

pub(crate) struct Reader {
    defs: MsgDefs,
    field: FieldPath,
    stamp: Option<(FieldPath, FieldPath)>,
    out: usize,
}

/// What reading gathers: the series, and the topics seen (with their types).
pub(crate) struct Gather<'a> {
    wanted: &'a [TopicField],
    opts: &'a BagOptions,
    series: Vec<Series>,
    seen: BTreeMap<String, String>,
}

impl Gather<'_> {
    /// The readers of the wanted fields on `ch`.
    pub(crate) fn readers(&mut self, file: &str, ch: &Channel) -> Result<Vec<Reader>, BagError> {
        self.seen.insert(ch.topic.clone(), ch.ty.clone());
        let mut rs = Vec::new();
        for (out, w) in self.wanted.iter().enumerate() {
            if w.topic == ch.topic {
                let r = channel_reader(file, ch, w, self.opts, out)?;
                self.series[out].ty = r.defs.root().to_string();
                self.series[out].header_time = r.stamp.is_some();
                rs.push(r);
            }
        }
        Ok(rs)
    }

    /// One message of `ch` through its readers.
    pub(crate) fn take(
        &mut self,
        file: &str,
        topic: &str,
        readers: &[Reader],
        (index, log_time): (u64, u64),
        data: &[u8],
    ) -> Result<(), BagError> {
        for r in readers {
            let decode = |p: &FieldPath| {
                r.defs.read(p, data).map_err(|source| BagError::Decode {
                    file: file.to_string(),
                    topic: topic.to_string(),
                    index,
                    log_time,
                    source: Box::new(source),
                })
            };
            let x = decode(&r.field)?;
            let t = match &r.stamp {
                Some((sec, nsec)) => decode(sec)? + decode(nsec)? * 1e-9,
                None => log_time as f64 * 1e-9,
            };
            if !x.is_finite() {
                return Err(BagError::NotFinite {
                    file: file.to_string(),
                    topic: topic.to_string(),
                    field: r.field.as_str().to_string(),
                    t,
                    value: x,
                });
            }
            let s = &mut self.series[r.out];
            s.t.push(t);
            s.x.push(x);
        }
        Ok(())
    }
}

/// Reads the series of each `wanted` field from the bag at `path`.
pub fn read_series(
    path: &Path,
    wanted: &[TopicField],
    opts: &BagOptions,
) -> Result<Vec<Series>, BagError> {
    let (storage, files) = bag_files(path)?;
    let mut g = Gather {
        wanted,
        opts,
        series: vec![Series::default(); wanted.len()],
        seen: BTreeMap::new(),
    };
    for file in &files {
        match storage {
            Storage::Mcap => read_mcap(file, &mut g)?,
            Storage::Sqlite3 => crate::sqlite::read(file, &mut g)?,
        }
    }
    let mut series = g.series;
    for (s, w) in series.iter_mut().zip(wanted) {
        if !g.seen.contains_key(&w.topic) {
            return Err(BagError::NoTopic {
                file: path.display().to_string(),
                topic: w.topic.clone(),
                available: g.seen.iter().map(|(t, ty)| format!("{t} ({ty})")).collect(),
            });
        }
        sort_by_time(s);
    }
    Ok(series)
}

fn read_mcap(file: &Path, g: &mut Gather<'_>) -> Result<(), BagError> {
    let name = file.display().to_string();
    let bytes = std::fs::read(file).map_err(|source| BagError::Io {
        file: name.clone(),
        source,
    })?;
    let mcap_err = |source| BagError::Mcap {
        file: name.clone(),
        source,
    };
    let stream =
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(mcap_err)?;
    // Per channel id: the readers of the wanted fields on it.
    let mut readers: HashMap<u16, Vec<Reader>> = HashMap::new();
    let mut counts: HashMap<u16, u64> = HashMap::new();
    for m in stream {
        let m = m.map_err(mcap_err)?;
        let ch = &m.channel;
        let index = counts.entry(ch.id).or_insert(0);
        *index += 1;
        let readers = match readers.entry(ch.id) {
            std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
            std::collections::hash_map::Entry::Vacant(slot) => {
                let c = Channel {
                    topic: ch.topic.clone(),
                    ty: ch.schema.as_ref().map_or(String::new(), |s| s.name.clone()),
                    message_encoding: ch.message_encoding.clone(),
                    schema: ch.schema.as_ref().map(|s| {
                        (
                            s.encoding.clone(),
                            String::from_utf8_lossy(&s.data).into_owned(),
                        )
                    }),
                };
                slot.insert(g.readers(&name, &c)?)
            }
        };
        g.take(&name, &ch.topic, readers, (*index, m.log_time), &m.data)?;
    }
    Ok(())
}

fn channel_reader(
    file: &str,
    ch: &Channel,
    w: &TopicField,
    opts: &BagOptions,
    out: usize,
) -> Result<Reader, BagError> {
    if ch.message_encoding != "cdr" {
        return Err(BagError::MessageEncoding {
            file: file.into(),
            topic: ch.topic.clone(),
            encoding: ch.message_encoding.clone(),
        });
    }
    let defs = definitions(file, ch, opts)?;
    let field = defs.path(&w.field).map_err(|source| BagError::Field {
        file: file.into(),
        topic: ch.topic.clone(),
        ty: ch.ty.clone(),
        field: w.field.clone(),
        source: Box::new(source),
    })?;
    let stamp = match opts.time {
        TimeSource::Header if defs.has_header() => Some((
            defs.path("header.stamp.sec").ok(),
            defs.path("header.stamp.nanosec").ok(),
        )),
        _ => None,
    }
    .and_then(|(s, n)| Some((s?, n?)));
    Ok(Reader {
        defs,
        field,
        stamp,
        out,
    })
}

/// The definitions of a channel's type: the file's own (`ros2msg`), else
/// `--msgdef`'s, else the built-in ones.
fn definitions(file: &str, ch: &Channel, opts: &BagOptions) -> Result<MsgDefs, BagError> {
    let parsed = |text: &str| {
        MsgDefs::parse(&ch.ty, text).map_err(|source| BagError::Definition {
            file: file.into(),
            topic: ch.topic.clone(),
            ty: ch.ty.clone(),
            source: Box::new(source),
        })
    };
    match &ch.schema {
        Some((enc, text)) if enc == "ros2msg" && !text.trim().is_empty() => return parsed(text),
        Some((enc, _)) if enc != "ros2msg" && !enc.is_empty() => {
            return Err(BagError::SchemaEncoding {
                file: file.into(),
                topic: ch.topic.clone(),
                ty: ch.ty.clone(),
                encoding: enc.clone(),
            })
        }
        _ => {}
    }
    let full = crate::ros2msg::interface_name(&crate::ros2msg::normalise(&ch.ty));
    if let Some(text) = opts.msgdefs.get(&full) {
        return parsed(text);
    }
    match crate::builtin_definition(&ch.ty) {
        Some(text) => parsed(text),
        None => Err(BagError::NoDefinition {
            file: file.into(),
            topic: ch.topic.clone(),
            ty: ch.ty.clone(),
        }),
    }
}

/// Sorts by time (a bag's log order need not be stamp order); of samples
/// with the same time the last one stays.
fn sort_by_time(s: &mut Series) {
    let mut idx: Vec<usize> = (0..s.t.len()).collect();
    idx.sort_by(|&a, &b| s.t[a].total_cmp(&s.t[b]).then(a.cmp(&b)));
    let (mut t, mut x) = (Vec::with_capacity(idx.len()), Vec::with_capacity(idx.len()));
    for i in idx {
        if t.last() == Some(&s.t[i]) {
            *x.last_mut().expect("same length") = s.x[i];
        } else {
            t.push(s.t[i]);
            x.push(s.x[i]);
        }
    }
    s.t = t;
    s.x = x;
}
