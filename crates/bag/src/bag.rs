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

/// The `.mcap` files of a bag: the file itself, or a rosbag2 folder's
/// `.mcap` files in name order (the order rosbag2 splits them in).
pub fn bag_files(path: &Path) -> Result<Vec<PathBuf>, BagError> {
    let name = path.display().to_string();
    let meta = std::fs::metadata(path).map_err(|source| BagError::Io {
        file: name.clone(),
        source,
    })?;
    if !meta.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let entries = std::fs::read_dir(path).map_err(|source| BagError::Io {
        file: name.clone(),
        source,
    })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    if files.is_empty() {
        let why = if path.join("metadata.yaml").exists() {
            "a rosbag2 folder without .mcap files (only MCAP storage is read, not sqlite3)"
        } else {
            "a folder with neither metadata.yaml nor .mcap files"
        };
        return Err(BagError::NotABag {
            path: name,
            why: why.into(),
        });
    }
    Ok(files)
}

struct Reader {
    defs: MsgDefs,
    field: FieldPath,
    stamp: Option<(FieldPath, FieldPath)>,
    out: usize,
}

/// Reads the series of each `wanted` field from the bag at `path`.
pub fn read_series(
    path: &Path,
    wanted: &[TopicField],
    time: TimeSource,
) -> Result<Vec<Series>, BagError> {
    let files = bag_files(path)?;
    let mut series: Vec<Series> = vec![Series::default(); wanted.len()];
    let mut seen: BTreeMap<String, String> = BTreeMap::new();
    for file in &files {
        let name = file.display().to_string();
        let bytes = std::fs::read(file).map_err(|source| BagError::Io {
            file: name.clone(),
            source,
        })?;
        let stream = mcap::MessageStream::new_with_options(
            &bytes,
            mcap::read::Options::IgnoreEndMagic.into(),
        )
        .map_err(|source| BagError::Mcap {
            file: name.clone(),
            source,
        })?;
        // Per channel id: the readers of the wanted fields on it.
        let mut readers: HashMap<u16, Vec<Reader>> = HashMap::new();
        let mut counts: HashMap<u16, u64> = HashMap::new();
        for m in stream {
            let m = m.map_err(|source| BagError::Mcap {
                file: name.clone(),
                source,
            })?;
            let ch = &m.channel;
            let index = counts.entry(ch.id).or_insert(0);
            *index += 1;
            let readers = match readers.entry(ch.id) {
                std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
                std::collections::hash_map::Entry::Vacant(slot) => {
                    let ty = ch.schema.as_ref().map_or("", |s| s.name.as_str());
                    seen.insert(ch.topic.clone(), ty.to_string());
                    let mut rs = Vec::new();
                    for (out, w) in wanted.iter().enumerate() {
                        if w.topic == ch.topic {
                            let r = channel_reader(&name, ch, w, time, out)?;
                            series[out].ty = r.defs.root().to_string();
                            series[out].header_time = r.stamp.is_some();
                            rs.push(r);
                        }
                    }
                    slot.insert(rs)
                }
            };
            for r in readers.iter() {
                let decode = |p: &FieldPath| {
                    r.defs.read(p, &m.data).map_err(|source| BagError::Decode {
                        file: name.clone(),
                        topic: ch.topic.clone(),
                        index: *index,
                        log_time: m.log_time,
                        source: Box::new(source),
                    })
                };
                let x = decode(&r.field)?;
                let t = match &r.stamp {
                    Some((sec, nsec)) => decode(sec)? + decode(nsec)? * 1e-9,
                    None => m.log_time as f64 * 1e-9,
                };
                let s = &mut series[r.out];
                if !x.is_finite() {
                    return Err(BagError::NotFinite {
                        file: name.clone(),
                        topic: ch.topic.clone(),
                        field: r.field.as_str().to_string(),
                        t,
                        value: x,
                    });
                }
                s.t.push(t);
                s.x.push(x);
            }
        }
    }
    for (s, w) in series.iter_mut().zip(wanted) {
        if !seen.contains_key(&w.topic) {
            return Err(BagError::NoTopic {
                file: path.display().to_string(),
                topic: w.topic.clone(),
                available: seen.iter().map(|(t, ty)| format!("{t} ({ty})")).collect(),
            });
        }
        sort_by_time(s);
    }
    Ok(series)
}

fn channel_reader(
    file: &str,
    ch: &mcap::Channel,
    w: &TopicField,
    time: TimeSource,
    out: usize,
) -> Result<Reader, BagError> {
    let Some(schema) = &ch.schema else {
        return Err(BagError::SchemaEncoding {
            file: file.into(),
            topic: ch.topic.clone(),
            ty: "none".into(),
            encoding: "(no schema)".into(),
        });
    };
    if schema.encoding != "ros2msg" {
        return Err(BagError::SchemaEncoding {
            file: file.into(),
            topic: ch.topic.clone(),
            ty: schema.name.clone(),
            encoding: schema.encoding.clone(),
        });
    }
    if ch.message_encoding != "cdr" {
        return Err(BagError::MessageEncoding {
            file: file.into(),
            topic: ch.topic.clone(),
            encoding: ch.message_encoding.clone(),
        });
    }
    let text = String::from_utf8_lossy(&schema.data);
    let defs = MsgDefs::parse(&schema.name, &text).map_err(|source| BagError::Definition {
        file: file.into(),
        topic: ch.topic.clone(),
        ty: schema.name.clone(),
        source: Box::new(source),
    })?;
    let field = defs.path(&w.field).map_err(|source| BagError::Field {
        file: file.into(),
        topic: ch.topic.clone(),
        ty: schema.name.clone(),
        field: w.field.clone(),
        source: Box::new(source),
    })?;
    let stamp = match time {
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
