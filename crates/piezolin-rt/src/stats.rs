//! Tick statistics: counts and a lateness histogram (1 µs bins up to 20 ms, then overflow).

/// Lateness histogram with percentiles. Allocates once, at construction.
/// # Example
/// ```
/// use piezolin_rt::Histogram;
///
/// let mut h = Histogram::new();
/// for us in 0..100 {
///     h.record(us * 1_000 + 500); // 0.5 µs … 99.5 µs
/// }
/// assert_eq!(h.count(), 100);
/// assert_eq!(h.quantile_ns(0.5), 50_000); // to the bin's upper edge (1 µs bins)
/// assert_eq!(h.max_ns(), 99_500);
/// ```
#[derive(Debug, Clone)]
pub struct Histogram {
    bins: Vec<u64>,
    count: u64,
    max_ns: u64,
    sum_ns: u128,
}

/// Bin width [ns].
const BIN_NS: u64 = 1000;
/// Bins before the overflow bin (20 ms).
const BINS: usize = 20_000;

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

impl Histogram {
    /// An empty histogram (its bins allocated now, once).
    pub fn new() -> Self {
        Self { bins: vec![0; BINS + 1], count: 0, max_ns: 0, sum_ns: 0 }
    }

    /// Records one lateness [ns]. No allocation.
    #[inline]
    pub fn record(&mut self, ns: u64) {
        let bin = ((ns / BIN_NS) as usize).min(BINS);
        self.bins[bin] += 1;
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
        self.sum_ns += u128::from(ns);
    }

    /// Latenesses recorded.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The largest lateness recorded [ns] (0 when empty).
    pub fn max_ns(&self) -> u64 {
        self.max_ns
    }

    /// The mean lateness [ns] (0 when empty).
    pub fn mean_ns(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum_ns as f64 / self.count as f64
        }
    }

    /// The `q`-quantile (0 ≤ q ≤ 1) [ns], to the bin's upper edge (1 µs resolution); the
    /// overflow bin reports the maximum.
    pub fn quantile_ns(&self, q: f64) -> u64 {
        if self.count == 0 {
            return 0;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, &c) in self.bins.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return if i == BINS { self.max_ns } else { ((i as u64 + 1) * BIN_NS).min(self.max_ns) };
            }
        }
        self.max_ns
    }

    /// Non-empty bins as `(lower edge ns, count)`, for plots.
    pub fn nonzero_bins(&self) -> Vec<(u64, u64)> {
        self.bins.iter().enumerate().filter(|(_, &c)| c > 0).map(|(i, &c)| (i as u64 * BIN_NS, c)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles() {
        let mut h = Histogram::new();
        for i in 0..1000u64 {
            h.record(i * 1000 + 500); // 0.5 µs … 999.5 µs
        }
        assert_eq!(h.count(), 1000);
        assert_eq!(h.quantile_ns(0.5), 500_000);
        assert_eq!(h.quantile_ns(0.99), 990_000);
        assert_eq!(h.quantile_ns(1.0), 999_500);
        h.record(1_000_000_000);
        assert_eq!(h.max_ns(), 1_000_000_000);
        assert_eq!(h.quantile_ns(1.0), 1_000_000_000);
    }
}
