//! A ROS 2 bag written from episodes, for benchmarks: the speed as
//! `nav_msgs/msg/Odometry` (`twist.twist.linear.x`, stamped) and the
//! propeller command as `std_msgs/msg/Float64` (`data`), CDR with the
//! `ros2msg` definitions ROS 2 stores, in one zstd-chunked `.mcap` file.
//! (The tests use bags written by Python's rosbags instead.)

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

use auvtwin_koopman::Episode;

use crate::record::RecordError;

/// A little-endian CDR writer (XCDR1: each primitive aligned to its size
/// from the end of the 4-byte header).
pub(crate) struct Cdr(pub(crate) Vec<u8>);

impl Cdr {
    pub(crate) fn new() -> Cdr {
        Cdr(vec![0, 1, 0, 0])
    }
    fn pad(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }
    pub(crate) fn u32(&mut self, x: u32) {
        self.pad(4);
        self.0.extend(x.to_le_bytes());
    }
    pub(crate) fn i32(&mut self, x: i32) {
        self.pad(4);
        self.0.extend(x.to_le_bytes());
    }
    pub(crate) fn f64(&mut self, x: f64) {
        self.pad(8);
        self.0.extend(x.to_le_bytes());
    }
    pub(crate) fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.0.extend(s.as_bytes());
        self.0.push(0);
    }
}

/// One Odometry message stamped `t` (Unix seconds) with forward speed `v`.
pub fn odometry_cdr(t: f64, v: f64) -> Vec<u8> {
    let mut c = Cdr::new();
    let sec = t.floor();
    c.i32(sec as i32);
    c.u32(((t - sec) * 1e9).round().min(999_999_999.0) as u32);
    c.string("odom");
    c.string("base_link");
    for x in [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] {
        c.f64(x);
    }
    for _ in 0..36 {
        c.f64(0.0);
    }
    for x in [v, 0.0, 0.0, 0.0, 0.0, 0.0] {
        c.f64(x);
    }
    for _ in 0..36 {
        c.f64(0.0);
    }
    c.0
}

/// One Float64 message.
pub fn float64_cdr(x: f64) -> Vec<u8> {
    let mut c = Cdr::new();
    c.f64(x);
    c.0
}

/// Writes `episodes` (their `t` taken as seconds after `start`, Unix time)
/// as `/odom` and `/cmd`; the command is logged 1 ms after its step
/// begins, the odometry 2 ms after its stamp. Returns the message count.
pub fn write_bag(path: &Path, episodes: &[Episode], start: f64) -> Result<u64, RecordError> {
    let file = path.display().to_string();
    let werr = |source| RecordError::Write {
        file: file.clone(),
        source,
    };
    let f = std::fs::File::create(path).map_err(|source| RecordError::Create {
        file: file.clone(),
        source,
    })?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .profile("ros2")
        .create(BufWriter::new(f))
        .map_err(werr)?;
    let odom_s = w
        .add_schema(
            "nav_msgs/msg/Odometry",
            "ros2msg",
            crate::builtin_definition("nav_msgs/msg/Odometry")
                .expect("built in")
                .as_bytes(),
        )
        .map_err(werr)?;
    let f64_s = w
        .add_schema("std_msgs/msg/Float64", "ros2msg", b"float64 data\n")
        .map_err(werr)?;
    let odom = w
        .add_channel(odom_s, "/odom", "cdr", &BTreeMap::new())
        .map_err(werr)?;
    let cmd = w
        .add_channel(f64_s, "/cmd", "cdr", &BTreeMap::new())
        .map_err(werr)?;
    let mut n = 0u64;
    let ns = |t: f64| (t * 1e9).round() as u64;
    for e in episodes {
        for k in 0..e.t.len() {
            let t = start + e.t[k];
            for (channel, log, data) in [
                (cmd, t + 0.001, float64_cdr(e.s[k])),
                (odom, t + 0.002, odometry_cdr(t, e.v[k])),
            ] {
                n += 1;
                let header = mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: n as u32,
                    log_time: ns(log),
                    publish_time: ns(log),
                };
                w.write_to_known_channel(&header, &data).map_err(werr)?;
            }
        }
    }
    w.finish().map_err(werr)?;
    Ok(n)
}
