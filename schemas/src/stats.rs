//! The one interval every cleartrace tool reports with a rate.

/// Wilson score 95% interval of `k` successes in `n` trials.
///
/// `(0, 1)` when `n` is zero: nothing is known. For 7 of 10 it is
/// `[0.397, 0.892]`.
pub fn wilson(k: u32, n: u32) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (all, none) = (k >= n, k == 0);
    let (n, p, z) = (
        f64::from(n),
        f64::from(k.min(n)) / f64::from(n),
        1.959_963_984_540_054f64,
    );
    let denom = 1.0 + z * z / n;
    let centre = p + z * z / (2.0 * n);
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt();
    // The bounds at 0/n and n/n are exact; rounding must not move them.
    let lo = if none {
        0.0
    } else {
        ((centre - half) / denom).max(0.0)
    };
    let hi = if all {
        1.0
    } else {
        ((centre + half) / denom).min(1.0)
    };
    (lo, hi)
}

#[cfg(test)]
mod tests {
    #[test]
    fn wilson_intervals_match_known_values() {
        let (lo, hi) = super::wilson(7, 10);
        assert!(
            (lo - 0.397).abs() < 5e-4 && (hi - 0.892).abs() < 5e-4,
            "{lo} {hi}"
        );
        let (lo, hi) = super::wilson(147, 210);
        assert!(
            (lo - 0.635).abs() < 5e-3 && (hi - 0.758).abs() < 5e-3,
            "{lo} {hi}"
        );
        assert_eq!(super::wilson(0, 10).0, 0.0);
        assert_eq!(super::wilson(10, 10).1, 1.0);
        assert_eq!(super::wilson(0, 0), (0.0, 1.0));
    }
}
