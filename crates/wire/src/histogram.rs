//! A fixed-size histogram of timings (µs), so that a service running for
//! days at 100 Hz keeps its latency figures in constant memory.

/// Sub-buckets per power of two: a relative resolution of 2^(1/32) − 1 ≈ 2.2 %.
const SUB: usize = 32;
/// The smallest bucketed value is 2^MIN_EXP µs (~8 ns); below it, bucket 0.
const MIN_EXP: i32 = -7;
/// Octaves covered: up to 2^(MIN_EXP + OCTAVES) µs (~134 s); above, the last bucket.
const OCTAVES: usize = 34;
const BUCKETS: usize = SUB * OCTAVES;

/// Reads a figure of a report back: a percentile of an empty histogram is
/// NaN, which JSON writes as `null` (`#[serde(deserialize_with =
/// "auvtwin_wire::figure")]`).
pub fn figure<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    use serde::Deserialize;
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Counts of values in logarithmic buckets, with the exact count, sum,
/// minimum and maximum. Percentiles are the geometric centre of their
/// bucket (within ~1.1 %), clamped to the exact minimum and maximum; the
/// first and last ranks are the exact minimum and maximum.
#[derive(Debug, Clone)]
pub struct Histogram {
    counts: Box<[u64; BUCKETS]>,
    n: u64,
    sum: f64,
    min: f64,
    max: f64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            counts: Box::new([0; BUCKETS]),
            n: 0,
            sum: 0.0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
        }
    }
}

fn bucket(v: f64) -> usize {
    if v.is_nan() || v <= 0.0 {
        return 0;
    }
    let pos = (v.log2() - MIN_EXP as f64) * SUB as f64;
    if pos < 0.0 {
        0
    } else {
        (pos as usize).min(BUCKETS - 1)
    }
}

fn centre(i: usize) -> f64 {
    2f64.powf(MIN_EXP as f64 + (i as f64 + 0.5) / SUB as f64)
}

impl Histogram {
    /// Adds one value (a NaN is ignored).
    pub fn record(&mut self, v: f64) {
        if v.is_nan() {
            return;
        }
        self.counts[bucket(v)] += 1;
        self.n += 1;
        self.sum += v;
        self.min = self.min.min(v);
        self.max = self.max.max(v);
    }

    /// Adds every value of `other`.
    pub fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(other.counts.iter()) {
            *a += b;
        }
        self.n += other.n;
        self.sum += other.sum;
        self.min = self.min.min(other.min);
        self.max = self.max.max(other.max);
    }

    pub fn count(&self) -> u64 {
        self.n
    }

    pub fn mean(&self) -> f64 {
        if self.n == 0 {
            f64::NAN
        } else {
            self.sum / self.n as f64
        }
    }

    /// The exact maximum (NaN when empty).
    pub fn max(&self) -> f64 {
        if self.n == 0 {
            f64::NAN
        } else {
            self.max
        }
    }

    /// The `p`-th percentile (nearest rank), NaN when empty.
    pub fn percentile(&self, p: f64) -> f64 {
        if self.n == 0 {
            return f64::NAN;
        }
        let rank = ((p / 100.0) * self.n as f64)
            .ceil()
            .clamp(1.0, self.n as f64) as u64;
        // The extremes are known exactly.
        if rank == 1 {
            return self.min;
        }
        if rank == self.n {
            return self.max;
        }
        let mut seen = 0;
        for (i, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return centre(i).clamp(self.min, self.max);
            }
        }
        self.max
    }
}

#[cfg(test)]
mod tests {
    use super::Histogram;

    #[test]
    fn a_figure_of_an_empty_histogram_reads_back_from_its_report() {
        #[derive(serde::Serialize, serde::Deserialize)]
        struct Report {
            #[serde(deserialize_with = "super::figure")]
            p99: f64,
        }
        let empty = Histogram::default().percentile(99.0);
        let text = serde_json::to_string(&Report { p99: empty }).unwrap();
        assert_eq!(text, r#"{"p99":null}"#);
        let back: Report = serde_json::from_str(&text).unwrap();
        assert!(back.p99.is_nan());
        let back: Report = serde_json::from_str(r#"{"p99":12.5}"#).unwrap();
        assert_eq!(back.p99, 12.5);
    }

    #[test]
    fn percentiles_are_within_the_bucket_resolution() {
        let mut h = Histogram::default();
        let mut exact: Vec<f64> = (1..=100_000)
            .map(|i| 0.5 + (i as f64 * 0.61803).fract() * 2000.0)
            .collect();
        for &v in &exact {
            h.record(v);
        }
        exact.sort_by(f64::total_cmp);
        for p in [1.0, 50.0, 90.0, 99.0, 99.9] {
            let rank = ((p / 100.0) * exact.len() as f64).ceil() as usize;
            let e = exact[rank - 1];
            let got = h.percentile(p);
            assert!(((got - e) / e).abs() < 0.025, "p{p}: {got} vs {e}");
        }
        assert_eq!(h.count(), 100_000);
        assert_eq!(h.max(), *exact.last().unwrap());
        assert_eq!(h.percentile(100.0), *exact.last().unwrap());
    }

    #[test]
    fn empty_tiny_huge_and_nan_values() {
        let mut h = Histogram::default();
        assert!(h.percentile(50.0).is_nan() && h.max().is_nan());
        h.record(f64::NAN);
        assert_eq!(h.count(), 0);
        h.record(0.0);
        h.record(1e-9);
        h.record(1e12);
        assert_eq!(h.count(), 3);
        assert_eq!(h.percentile(1.0), 0.0);
        assert_eq!(h.percentile(100.0), 1e12);
    }
}
