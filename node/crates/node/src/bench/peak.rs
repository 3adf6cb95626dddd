//! The ros2_benchmark way of reading a node's capacity, without the I/O: a binary search for
//! the highest input rate the node keeps up with, and iterations of a fixed rate summarised
//! without their best and worst run.

use serde::Serialize;

/// A rate passes when at most this fraction of the expected forecasts is missed.
pub const MAX_MISSED_FRACTION: f64 = 0.05;

/// Binary search for the highest passing input rate in `[lo, hi]`, Hz, to within
/// `resolution` Hz. Ask [`PeakSearch::next`] for the rate to try, run it, report with
/// [`PeakSearch::record`]; when `next` gives `None`, [`PeakSearch::peak`] is the answer.
#[derive(Debug, Clone, Serialize)]
pub struct PeakSearch {
    lo: f64,
    hi: f64,
    resolution: f64,
    /// Highest rate that passed so far.
    best: Option<f64>,
    /// Every rate tried, and whether it passed.
    pub tried: Vec<(f64, bool)>,
    done: bool,
}

impl PeakSearch {
    pub fn new(lo: f64, hi: f64, resolution: f64) -> Self {
        PeakSearch {
            lo,
            hi,
            resolution: resolution.max(1e-3),
            best: None,
            tried: Vec::new(),
            done: !(lo > 0.0 && hi >= lo),
        }
    }

    /// The next rate to try: the bounds first, then midpoints.
    pub fn next(&self) -> Option<f64> {
        if self.done {
            return None;
        }
        Some(match self.tried.len() {
            0 => self.lo,
            1 => self.hi,
            _ => (self.lo + self.hi) / 2.0,
        })
    }

    /// The outcome of running `rate` (the rate [`PeakSearch::next`] gave).
    pub fn record(&mut self, rate: f64, passed: bool) {
        self.tried.push((rate, passed));
        match self.tried.len() {
            // Not even the lowest rate: no peak in range.
            1 if !passed => self.done = true,
            1 => self.best = Some(rate),
            // The highest passes: the peak is at least `hi`.
            2 if passed => {
                self.best = Some(rate);
                self.done = true;
            }
            2 => {}
            _ if passed => {
                self.best = Some(rate);
                self.lo = rate;
            }
            _ => self.hi = rate,
        }
        if self.tried.len() >= 2 && self.hi - self.lo <= self.resolution {
            self.done = true;
        }
    }

    /// Highest rate that passed, Hz (None: not even the lowest).
    pub fn peak(&self) -> Option<f64> {
        self.best
    }
}

/// Whether a run passes: missed forecasts within [`MAX_MISSED_FRACTION`] of those expected.
pub fn passes(missed: usize, expected: usize) -> bool {
    expected > 0 && missed as f64 <= MAX_MISSED_FRACTION * expected as f64
}

/// Mean of `values` without the lowest and the highest when there are at least three (as
/// ros2_benchmark drops the best and worst iteration); `None` when empty.
pub fn trimmed_mean(values: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let kept = if v.len() >= 3 {
        &v[1..v.len() - 1]
    } else {
        &v[..]
    };
    Some(kept.iter().sum::<f64>() / kept.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn search(capacity: f64) -> (Option<f64>, Vec<(f64, bool)>) {
        let mut s = PeakSearch::new(5.0, 100.0, 1.0);
        while let Some(r) = s.next() {
            s.record(r, r <= capacity);
        }
        (s.peak(), s.tried)
    }

    #[test]
    fn finds_the_capacity_to_the_resolution() {
        let (peak, tried) = search(13.7);
        let p = peak.unwrap();
        assert!(p <= 13.7 && p > 12.7, "{p} {tried:?}");
        assert!(tried.len() <= 10, "{tried:?}");
        assert_eq!(search(200.0).0, Some(100.0));
        assert_eq!(search(4.0).0, None);
        assert_eq!(search(5.0).0, Some(5.0));
    }

    #[test]
    fn pass_rule_and_trimmed_mean() {
        assert!(passes(5, 100) && !passes(6, 100) && !passes(0, 0));
        assert_eq!(trimmed_mean(&[1.0, 100.0, 2.0, 3.0, -50.0]), Some(2.0));
        assert_eq!(trimmed_mean(&[1.0, 3.0]), Some(2.0));
        assert_eq!(trimmed_mean(&[]), None);
    }
}
