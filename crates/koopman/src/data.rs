//! Episodes of logged samples and the CSV format `fit --csv` reads.
//!
//! Columns (header required, any order, extra columns ignored):
//! `episode` (any text; rows of several episodes may interleave, as in a
//! fleet's log), `t` (seconds, strictly increasing inside an episode), `v` (surge speed, m/s) and `s`
//! (propeller speed applied from this row's time to the next row's). Each
//! pair of consecutive rows of one episode gives one sample
//! `(v_k, s_k, v_{k+1})`; rows of different episodes are never paired.

use std::io::{Read, Write};

use crate::fit::{FitError, GramAccumulator};

/// One uninterrupted run: `t[k]`, `v[k]`, and `s[k]` applied over `[t[k], t[k+1])`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Episode {
    pub id: String,
    pub t: Vec<f64>,
    pub v: Vec<f64>,
    pub s: Vec<f64>,
}

impl Episode {
    /// Samples this episode contributes (`rows − 1`).
    pub fn samples(&self) -> usize {
        self.v.len().saturating_sub(1)
    }

    /// Folds this episode's samples into an accumulator.
    pub fn accumulate(&self, acc: &mut GramAccumulator) -> Result<(), FitError> {
        if self.v.len() < 2 {
            return Ok(());
        }
        acc.push_episode(&self.v, &self.s[..self.v.len() - 1])
    }
}

/// A CSV log that cannot be used, naming the line and the value.
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    #[error("{source_name}: {message}")]
    Io {
        source_name: String,
        message: String,
    },
    #[error("{source_name}: missing column `{column}` (header has: {header})")]
    MissingColumn {
        source_name: String,
        column: &'static str,
        header: String,
    },
    #[error("{source_name}:{line}: column `{column}`: {value:?} is not a number")]
    NotANumber {
        source_name: String,
        line: u64,
        column: &'static str,
        value: String,
    },
    #[error("{source_name}:{line}: column `{column}`: {value} is not finite")]
    NonFinite {
        source_name: String,
        line: u64,
        column: &'static str,
        value: String,
    },
    #[error("{source_name}:{line}: time goes backwards in episode {episode:?}: t = {t} after t = {prev}")]
    TimeBackwards {
        source_name: String,
        line: u64,
        episode: String,
        t: f64,
        prev: f64,
    },
    #[error("{source_name}: only {usable} usable samples (consecutive row pairs inside an episode); a lifted dimension of {lifted_dim} needs at least {needed}")]
    TooFewRows {
        source_name: String,
        usable: usize,
        lifted_dim: usize,
        needed: usize,
    },
}

/// Episodes read from a CSV, and what was dropped from its end.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CsvLog {
    pub episodes: Vec<Episode>,
    /// The line of a last record with too few fields and no newline after
    /// it, dropped: the part of a line that a writer killed in the middle
    /// of it leaves (`twin --log-out`).
    pub partial_last_line: Option<u64>,
}

/// Reads episodes from CSV. `source_name` labels error messages (a path).
pub fn read_csv<R: Read>(reader: R, source_name: &str) -> Result<Vec<Episode>, CsvError> {
    read_csv_log(reader, source_name).map(|log| log.episodes)
}

/// The last byte a reader has given.
struct Tail<R> {
    inner: R,
    last: std::rc::Rc<std::cell::Cell<Option<u8>>>,
}

impl<R: Read> Read for Tail<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        if n > 0 {
            self.last.set(Some(buf[n - 1]));
        }
        Ok(n)
    }
}

/// Reads episodes from CSV, as [`read_csv`], and says which partial last
/// line it dropped. Any other record with the wrong number of fields is an
/// error naming its line.
pub fn read_csv_log<R: Read>(reader: R, source_name: &str) -> Result<CsvLog, CsvError> {
    let name = source_name.to_string();
    let last = std::rc::Rc::new(std::cell::Cell::new(None));
    let mut rdr = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .flexible(false)
        .from_reader(Tail {
            inner: reader,
            last: last.clone(),
        });
    let headers = rdr
        .headers()
        .map_err(|e| CsvError::Io {
            source_name: name.clone(),
            message: e.to_string(),
        })?
        .clone();
    let col = |c: &'static str| {
        headers
            .iter()
            .position(|h| h == c)
            .ok_or_else(|| CsvError::MissingColumn {
                source_name: name.clone(),
                column: c,
                header: headers.iter().collect::<Vec<_>>().join(","),
            })
    };
    let (ie, it, iv, is) = (col("episode")?, col("t")?, col("v")?, col("s")?);
    let mut episodes: Vec<Episode> = Vec::new();
    let mut index: std::collections::HashMap<String, usize> = std::collections::HashMap::new();
    let mut record = csv::StringRecord::new();
    let mut partial_last_line = None;
    loop {
        let io = |e: csv::Error| CsvError::Io {
            source_name: name.clone(),
            message: e.to_string(),
        };
        let more = match rdr.read_record(&mut record) {
            Ok(more) => more,
            Err(e) => match e.kind() {
                csv::ErrorKind::UnequalLengths {
                    pos,
                    expected_len,
                    len,
                } if len < expected_len => {
                    let line = pos.as_ref().map_or(0, |p| p.line());
                    // A short record is a cut line only if nothing follows
                    // it, not even its newline.
                    let end = matches!(rdr.read_record(&mut record), Ok(false));
                    if end && last.get() != Some(b'\n') {
                        partial_last_line = Some(line);
                        break;
                    }
                    return Err(io(e));
                }
                _ => return Err(io(e)),
            },
        };
        if !more {
            break;
        }
        let line = record.position().map_or(0, |p| p.line());
        let field = |i: usize, c: &'static str| -> Result<f64, CsvError> {
            let raw = record.get(i).unwrap_or("");
            let v: f64 = raw.parse().map_err(|_| CsvError::NotANumber {
                source_name: name.clone(),
                line,
                column: c,
                value: raw.to_string(),
            })?;
            if !v.is_finite() {
                return Err(CsvError::NonFinite {
                    source_name: name.clone(),
                    line,
                    column: c,
                    value: raw.to_string(),
                });
            }
            Ok(v)
        };
        let id = record.get(ie).unwrap_or("").to_string();
        let (t, v, s) = (field(it, "t")?, field(iv, "v")?, field(is, "s")?);
        // Rows of several episodes may interleave (a fleet's log): each row
        // joins its own episode, in which time must increase.
        let at = match episodes.last() {
            Some(e) if e.id == id => episodes.len() - 1,
            _ => match index.get(&id) {
                Some(&i) => i,
                None => {
                    index.insert(id.clone(), episodes.len());
                    episodes.push(Episode {
                        id: id.clone(),
                        ..Episode::default()
                    });
                    episodes.len() - 1
                }
            },
        };
        let ep = &mut episodes[at];
        if let Some(&prev) = ep.t.last() {
            if t <= prev {
                return Err(CsvError::TimeBackwards {
                    source_name: name,
                    line,
                    episode: id,
                    t,
                    prev,
                });
            }
        }
        ep.t.push(t);
        ep.v.push(v);
        ep.s.push(s);
    }
    Ok(CsvLog {
        episodes,
        partial_last_line,
    })
}

/// Checks that `episodes` hold enough samples for a lifted dimension.
pub fn check_usable(
    episodes: &[Episode],
    lifted_dim: usize,
    source_name: &str,
) -> Result<usize, CsvError> {
    let usable: usize = episodes.iter().map(Episode::samples).sum();
    let needed = lifted_dim + 1;
    if usable < needed {
        return Err(CsvError::TooFewRows {
            source_name: source_name.to_string(),
            usable,
            lifted_dim,
            needed,
        });
    }
    Ok(usable)
}

/// Writes episodes in the format [`read_csv`] reads (floats round-trip exactly).
pub fn write_csv<W: Write>(episodes: &[Episode], mut w: W) -> std::io::Result<()> {
    writeln!(w, "episode,t,v,s")?;
    for e in episodes {
        for k in 0..e.v.len() {
            writeln!(w, "{},{:?},{:?},{:?}", e.id, e.t[k], e.v[k], e.s[k])?;
        }
    }
    w.flush()
}
