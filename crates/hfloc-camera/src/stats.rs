//! Fixed-size latency histogram: percentiles over hours of frames without storing them.

use std::time::Duration;

/// Values below this are counted exactly; above, each power of two is split into this many
/// buckets, so any percentile is within 1/64 (1.6 %) of the true value.
const SUB_BUCKETS: u32 = 64;
const SUB_BITS: u32 = SUB_BUCKETS.trailing_zeros();
/// Buckets to cover all of `u32` microseconds (71 minutes).
const BUCKETS: usize = (SUB_BUCKETS + (32 - SUB_BITS) * SUB_BUCKETS) as usize;

/// Log-linear histogram of microsecond latencies. Its size is fixed (about 14 KiB), recording
/// is a few instructions, and nothing allocates after construction.
#[derive(Clone)]
pub struct LatencyHistogram {
    counts: Box<[u64; BUCKETS]>,
    count: u64,
    sum_us: u64,
    max_us: u32,
}

impl std::fmt::Debug for LatencyHistogram {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LatencyHistogram")
            .field("count", &self.count)
            .field("p50_us", &self.percentile_us(0.5))
            .field("p99_us", &self.percentile_us(0.99))
            .field("max_us", &self.max_us)
            .finish()
    }
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

fn bucket_of(value: u32) -> usize {
    if value < SUB_BUCKETS {
        return value as usize;
    }
    let exponent = 31 - value.leading_zeros(); // >= SUB_BITS
    let shift = exponent - SUB_BITS;
    let sub = (value >> shift) - SUB_BUCKETS;
    (SUB_BUCKETS + shift * SUB_BUCKETS + sub) as usize
}

/// Middle of a bucket's value range, as the value reported for it.
fn bucket_value(index: usize) -> u32 {
    let index = index as u32;
    if index < SUB_BUCKETS {
        return index;
    }
    let shift = (index - SUB_BUCKETS) / SUB_BUCKETS;
    let sub = (index - SUB_BUCKETS) % SUB_BUCKETS;
    let low = (SUB_BUCKETS + sub) << shift;
    low + ((1u32 << shift) >> 1)
}

impl LatencyHistogram {
    /// The one allocation: the bucket array.
    pub fn new() -> Self {
        Self {
            counts: Box::new([0; BUCKETS]),
            count: 0,
            sum_us: 0,
            max_us: 0,
        }
    }

    pub fn record(&mut self, latency: Duration) {
        let us = u32::try_from(latency.as_micros()).unwrap_or(u32::MAX);
        self.record_us(us);
    }

    pub fn record_us(&mut self, us: u32) {
        self.counts[bucket_of(us)] += 1;
        self.count += 1;
        self.sum_us += u64::from(us);
        self.max_us = self.max_us.max(us);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn max_us(&self) -> u32 {
        self.max_us
    }

    pub fn mean_us(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum_us as f64 / self.count as f64
        }
    }

    /// The value below which a `quantile` (0..=1) of the recordings fall; 0 when empty.
    pub fn percentile_us(&self, quantile: f64) -> u32 {
        if self.count == 0 {
            return 0;
        }
        let rank = ((quantile.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (index, &bucket) in self.counts.iter().enumerate() {
            seen += bucket;
            if seen >= rank {
                return bucket_value(index).min(self.max_us);
            }
        }
        self.max_us
    }

    /// Forgets all recordings, keeping the buckets.
    pub fn clear(&mut self) {
        self.counts.fill(0);
        self.count = 0;
        self.sum_us = 0;
        self.max_us = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_values_are_exact() {
        let mut histogram = LatencyHistogram::new();
        for us in 1..=50 {
            histogram.record_us(us);
        }
        assert_eq!(histogram.percentile_us(0.5), 25);
        assert_eq!(histogram.percentile_us(1.0), 50);
        assert_eq!(histogram.max_us(), 50);
    }

    #[test]
    fn large_values_are_within_two_percent() {
        let mut histogram = LatencyHistogram::new();
        for ms in 1..=100u32 {
            histogram.record_us(ms * 1000);
        }
        let p50 = f64::from(histogram.percentile_us(0.5));
        let p99 = f64::from(histogram.percentile_us(0.99));
        assert!((p50 - 50_000.0).abs() / 50_000.0 < 0.02, "p50 {p50}");
        assert!((p99 - 99_000.0).abs() / 99_000.0 < 0.02, "p99 {p99}");
    }

    #[test]
    fn every_u32_has_a_bucket() {
        assert!(bucket_of(u32::MAX) < BUCKETS);
        let mut histogram = LatencyHistogram::new();
        histogram.record(Duration::from_secs(1 << 40));
        assert_eq!(histogram.max_us(), u32::MAX);
    }

    #[test]
    fn buckets_are_monotonic_and_contain_their_value() {
        let mut previous = 0;
        for value in (0..1_000_000u32).step_by(97) {
            let bucket = bucket_of(value);
            assert!(bucket >= previous);
            previous = bucket;
            let reported = bucket_value(bucket);
            assert!(f64::from(reported.abs_diff(value)) <= 1.0 + f64::from(value) / 64.0);
        }
    }

    #[test]
    fn empty_histogram_reports_zero_and_clear_empties() {
        let mut histogram = LatencyHistogram::new();
        assert_eq!(histogram.percentile_us(0.99), 0);
        histogram.record_us(7);
        histogram.clear();
        assert_eq!(histogram.count(), 0);
        assert_eq!(histogram.percentile_us(0.5), 0);
    }
}
